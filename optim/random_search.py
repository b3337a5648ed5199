"""Random search (uniform sampling in the box) and the ask/tell bookkeeping shared with BO.

:class:`BoxOptimizer` holds what every optimiser over a box needs: validated bounds, the history of
told points (raw values, non-finite ones included), the best point so far, a seeded numpy
``Generator`` and a JSON-serialisable state.  :class:`RandomSearch` is the paper's baseline
("random testing"); :class:`optim.BayesianOptimizer` builds on the same base.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from optim.constraints import Constraints

__all__ = ["RandomSearch", "BoxOptimizer"]

STATE_VERSION = 1


def validate_bounds(bounds: Any) -> np.ndarray:
    """Bounds as a float array (d, 2) of finite [low, high] rows, low < high, else ValueError."""
    try:
        arr = np.array(bounds, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"bounds must be an array-like of shape (d, 2) of numbers: {exc}"
        ) from None
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ValueError(
            f"bounds must have shape (d, 2) with d >= 1 rows [low, high], got {arr.shape}"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError("bounds must be finite")
    bad = np.flatnonzero(arr[:, 0] >= arr[:, 1])
    if bad.size:
        raise ValueError(
            f"bounds must satisfy low < high in every row; violated in rows {bad.tolist()}"
        )
    return arr


def validate_seed(seed: Any) -> int:
    """A non-negative Python int seed, else ValueError."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def validate_constraints(constraints: Any) -> Constraints | None:
    """None or an :class:`optim.Constraints`, else ValueError."""
    if constraints is None or isinstance(constraints, Constraints):
        return constraints
    raise ValueError(
        "constraints must be an optim.Constraints(fun, sample) or None, got "
        f"{type(constraints).__name__}"
    )


#: calls of the sampler an ask makes before giving up on finding a feasible point
SAMPLE_ATTEMPTS = 10


def _encode_float(v: float) -> float | str:
    """JSON has no NaN/inf: non-finite values become strings (finite floats round-trip exactly)."""
    return float(v) if math.isfinite(v) else repr(float(v))


def _decode_float(v: float | str) -> float:
    return float(v)


class BoxOptimizer:
    """Shared base: bounds, seeded RNG, history, best point, ``tell`` and state round trip."""

    kind = "BoxOptimizer"

    def __init__(self, bounds: Any, seed: int = 0) -> None:
        self.bounds = validate_bounds(bounds)
        self.seed = validate_seed(seed)
        self._lo = self.bounds[:, 0].copy()
        self._width = self.bounds[:, 1] - self.bounds[:, 0]
        self._rng = np.random.default_rng(self.seed)
        d = self.bounds.shape[0]
        self._X = np.empty((0, d))
        self._y = np.empty(0)
        self.constraints: Constraints | None = None

    def _feasible_draw(self, n: int) -> np.ndarray:
        """n feasible points (n, d) from the constraints' sampler, original coordinates.

        Calls ``sample(rng, still missing)`` until n rows are found, at most SAMPLE_ATTEMPTS
        times (the rows are checked by :meth:`Constraints.draw`); ValueError if it falls short.
        """
        got: list[np.ndarray] = []
        count = 0
        for _ in range(SAMPLE_ATTEMPTS):
            rows = self.constraints.draw(self._rng, n - count, self.bounds)
            got.append(rows)
            count += rows.shape[0]
            if count >= n:
                return np.vstack(got)
        raise ValueError(
            f"{self.constraints.name}: the sampler found only {count} of {n} feasible points in "
            f"{SAMPLE_ATTEMPTS} calls"
        )

    # ------------------------------------------------------------------ history
    @property
    def dim(self) -> int:
        """Number of variables d."""
        return self.bounds.shape[0]

    @property
    def X(self) -> np.ndarray:
        """Told points (n, d) in the original coordinates (a copy)."""
        return self._X.copy()

    @property
    def y(self) -> np.ndarray:
        """Told values (n,), raw: non-finite values are kept as told (a copy)."""
        return self._y.copy()

    @property
    def n_told(self) -> int:
        """Number of told observations."""
        return int(self._y.shape[0])

    @property
    def best_y(self) -> float:
        """Smallest finite told value; ``inf`` if none is finite yet."""
        finite = np.isfinite(self._y)
        return float(self._y[finite].min()) if finite.any() else math.inf

    @property
    def best_x(self) -> np.ndarray | None:
        """Point of the smallest finite told value (first one on ties); ``None`` if none yet."""
        finite = np.flatnonzero(np.isfinite(self._y))
        if finite.size == 0:
            return None
        return self._X[finite[np.argmin(self._y[finite])]].copy()

    # ------------------------------------------------------------------ coordinates
    def _to_unit(self, x: np.ndarray) -> np.ndarray:
        return (x - self._lo) / self._width

    def _from_unit(self, u: np.ndarray) -> np.ndarray:
        # clip: lo + 1 * width can round one ulp past hi
        return np.clip(self._lo + u * self._width, self.bounds[:, 0], self.bounds[:, 1])

    # ------------------------------------------------------------------ tell
    def tell(self, x: Any, y: Any) -> None:
        """Record observation(s): ``x`` (d,) with scalar ``y``, or ``x`` (k, d) with ``y`` (k,).

        Points must lie inside the bounds.  ``y`` may be non-finite (a failed evaluation); it is
        stored as told and handled by the optimiser (see its documentation).
        """
        xs, ys = self._validate_tell(x, y)
        self._X = np.vstack([self._X, xs])
        self._y = np.concatenate([self._y, ys])

    def _validate_tell(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        d = self.dim
        try:
            xs = np.array(x, dtype=float)
            ys = np.array(y, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"x must be numbers of shape ({d},) or (k, {d}) and y numbers: {exc}"
            ) from None
        if xs.ndim == 1:
            if xs.shape != (d,):
                raise ValueError(
                    f"x must have shape ({d},) (or (k, {d}) with y of shape (k,)), got {xs.shape}"
                )
            if ys.size != 1 or ys.ndim > 1:
                raise ValueError(
                    f"y must be a scalar when x has shape ({d},), got shape {ys.shape}"
                )
            xs, ys = xs[None, :], ys.reshape(1)
        elif xs.ndim == 2:
            if xs.shape[1] != d:
                raise ValueError(f"x must have shape (k, {d}), got {xs.shape}")
            if ys.shape != (xs.shape[0],):
                raise ValueError(f"y must have shape ({xs.shape[0]},) to match x, got {ys.shape}")
        else:
            raise ValueError(f"x must have shape ({d},) or (k, {d}), got {xs.shape}")
        if not np.all(np.isfinite(xs)):
            raise ValueError("x must be finite")
        tol = 1e-12 * self._width
        outside = (xs < self.bounds[:, 0] - tol) | (xs > self.bounds[:, 1] + tol)
        if outside.any():
            rows = np.flatnonzero(outside.any(axis=1)).tolist()
            raise ValueError(
                f"x must lie inside the bounds [low, high] per variable; rows {rows} do not"
            )
        return xs, ys

    # ------------------------------------------------------------------ state
    def _base_state(self) -> dict:
        return {
            "kind": self.kind,
            "version": STATE_VERSION,
            "bounds": self.bounds.tolist(),
            "seed": self.seed,
            "X": self._X.tolist(),
            "y": [_encode_float(v) for v in self._y],
            "rng": self._rng.bit_generator.state,
        }

    def _restore_base(self, state: dict) -> None:
        X = np.array(state["X"], dtype=float).reshape(-1, self.dim)
        y = np.array([_decode_float(v) for v in state["y"]], dtype=float)
        if X.shape[0] != y.shape[0]:
            raise ValueError("state: X and y have different lengths")
        self._X, self._y = X, y
        self._rng.bit_generator.state = state["rng"]

    @classmethod
    def _check_state(cls, state: dict, constraints: Constraints | None = None) -> None:
        if not isinstance(state, dict) or state.get("kind") != cls.kind:
            raise ValueError(f"state must be a dict produced by {cls.kind}.state()")
        if state.get("version") != STATE_VERSION:
            raise ValueError(
                f"state version {state.get('version')!r} is not supported "
                f"(expected {STATE_VERSION})"
            )
        validate_constraints(constraints)
        recorded = state.get("constraints")
        given = None if constraints is None else constraints.name
        if recorded != given:
            raise ValueError(
                f"state was made with constraints {recorded!r} but from_state was given "
                f"{given!r}; pass the same optim.Constraints (matched by name)"
            )

    def state(self) -> dict:
        """JSON-serialisable snapshot; ``from_state`` resumes it exactly (RNG state included)."""
        st = self._base_state()
        if self.constraints is not None:
            st["constraints"] = self.constraints.name
        return st


class RandomSearch(BoxOptimizer):
    """Uniform random sampling in the box, with the same ask/tell interface as BayesianOptimizer.

    Each ``ask`` draws one point uniformly from the box with the seeded generator, independent of
    the told values; ``ask_batch(q)`` draws q points exactly as q calls of ``ask`` would.

    With ``constraints`` (:class:`optim.Constraints`) the points come from its feasible sampler
    instead: ``ask()`` is ``sample(rng, 1)``, ``ask_batch(q)`` one ``sample(rng, q)`` call (topped
    up by further calls if it returns fewer rows), every row checked to be feasible.  Then
    ``ask_batch(q)`` equals q ``ask()`` calls only if the sampler draws row by row.
    """

    kind = "RandomSearch"

    def __init__(
        self, bounds: Any, seed: int = 0, *, constraints: Constraints | None = None
    ) -> None:
        super().__init__(bounds, seed)
        self.constraints = validate_constraints(constraints)

    def ask(self) -> np.ndarray:
        """Next point (d,): uniform in the box (or from the constraints' sampler)."""
        if self.constraints is not None:
            return self._feasible_draw(1)[0]
        return self._from_unit(self._rng.random(self.dim))

    def ask_batch(self, q: int) -> np.ndarray:
        """q points (q, d), identical to q successive ``ask`` calls (unconstrained)."""
        q = _validate_q(q)
        if self.constraints is not None:
            return self._feasible_draw(q)
        # one (q, d) draw consumes the generator exactly as q draws of d values do
        return self._from_unit(self._rng.random((q, self.dim)))

    @classmethod
    def from_state(cls, state: dict, constraints: Constraints | None = None) -> RandomSearch:
        """Rebuild an optimiser from ``state()``; subsequent asks are bit-identical.

        A state made with constraints needs the same constraints (checked by name).
        """
        cls._check_state(state, constraints)
        opt = cls(state["bounds"], seed=state["seed"], constraints=constraints)
        opt._restore_base(state)
        return opt


def _validate_q(q: Any) -> int:
    if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or q < 1:
        raise ValueError(f"q must be a positive integer, got {q!r}")
    return int(q)
