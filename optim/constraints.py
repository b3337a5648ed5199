"""Known constraints for the optimisers: inequalities g(x) <= 0 with Jacobians and a sampler.

The caller supplies two callbacks (docs/optim.md, "Known constraints"):

* ``fun(X) -> (g, dg)`` for rows X (m, d) in the optimiser's original coordinates: ``g`` (m, k)
  and its Jacobian ``dg`` (m, k, d).  A point is feasible iff every ``g[i, j] <= 0``; a NaN
  entry (a point the callback cannot evaluate) makes it infeasible.  Cheap, deterministic,
  vectorised.
* ``sample(rng, n) -> X`` (n', d) with n' <= n feasible points inside the box, deterministic
  given the state of the numpy ``Generator`` ``rng`` (fewer rows when it cannot find more).

The shape of the interface follows BoTorch's ``optimize_acqf(nonlinear_inequality_constraints=...,
batch_initial_conditions=...)`` (intra-point constraints and caller-supplied feasible starts), with
the sign convention g <= 0 and vectorised callbacks instead of one call per point.

:func:`band` builds such constraints for a neighbourhood ``||h(x)|| <= tol`` of a manifold
``h(x) = 0`` (an equality met within a tolerance), with a Gauss-Newton projection sampler.
Nothing here knows of the arm.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["Constraints", "band", "band_sampler"]


class Constraints:
    """Cheap known inequality constraints ``g(x) <= 0`` and a sampler of their feasible set.

    Parameters
    ----------
    fun:
        ``fun(X)`` with X (m, d) returns ``(g, dg)``: g (m, k), dg (m, k, d) (the Jacobian of each
        of the k constraints w.r.t. x, original coordinates).  NaN marks a point it cannot
        evaluate (infeasible).
    sample:
        ``sample(rng, n)`` returns at most n feasible points (n', d) inside the box,
        deterministic given the state of ``rng`` (a ``numpy.random.Generator``).
    name:
        Label stored in the optimiser's state (a resumed optimiser checks it) and used in
        messages.
    exact:
        Optional ``exact(X)`` returning a boolean mask (m,): the authoritative feasibility of
        candidate points, for when ``fun`` is a fast local model that can disagree with it in
        places (the arm's warm-started rest-posture solves can land on another equilibrium
        than the movement reaches).  BO never proposes a point it rejects: the acquisition's
        candidates (starts and end points) are checked with it before one is chosen.

    The optimisers call the callbacks in a deterministic order, so callbacks may keep internal
    warm-start state as long as it is itself deterministic.  Every returned array is checked
    (:meth:`evaluate`, :meth:`draw`): a wrong shape or an infeasible sample raises ValueError.
    """

    def __init__(
        self,
        fun: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
        sample: Callable[[np.random.Generator, int], np.ndarray],
        *,
        name: str = "constraints",
        exact: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        if not callable(fun):
            raise ValueError(f"Constraints: fun must be callable, got {type(fun).__name__}")
        if not callable(sample):
            raise ValueError(
                f"Constraints: sample must be callable, got {type(sample).__name__}"
            )
        if not isinstance(name, str) or not name:
            raise ValueError(f"Constraints: name must be a non-empty string, got {name!r}")
        if exact is not None and not callable(exact):
            raise ValueError(f"Constraints: exact must be callable, got {type(exact).__name__}")
        self.fun = fun
        self.sample = sample
        self.name = name
        self.exact = exact
        self.n_constraints: int | None = None  # k, known after the first evaluation
        self.n_fun_points = 0  # rows evaluated so far (diagnostics)

    def __repr__(self) -> str:
        return f"Constraints(name={self.name!r})"

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, X: Any) -> tuple[np.ndarray, np.ndarray]:
        """``fun(X)`` checked: g (m, k) and dg (m, k, d) as float arrays; X (m, d) or (d,)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        m, d = X.shape
        out = self.fun(X)
        try:
            g, dg = out
            g = np.asarray(g, dtype=float)
            dg = np.asarray(dg, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"{self.name}: fun(X) must return a pair (g, dg) of numeric arrays; "
                f"for X of shape {X.shape} it returned {type(out).__name__}: {exc}"
            ) from None
        if g.ndim != 2 or g.shape[0] != m or g.shape[1] < 1:
            raise ValueError(
                f"{self.name}: fun(X) must return g of shape (m, k) = ({m}, k), k >= 1, for X of "
                f"shape {X.shape}; got g of shape {g.shape}"
            )
        k = g.shape[1]
        if dg.shape != (m, k, d):
            raise ValueError(
                f"{self.name}: fun(X) must return dg of shape (m, k, d) = ({m}, {k}, {d}); got "
                f"{dg.shape}"
            )
        if self.n_constraints is None:
            self.n_constraints = k
        elif k != self.n_constraints:
            raise ValueError(
                f"{self.name}: fun returned {k} constraints, earlier {self.n_constraints}"
            )
        self.n_fun_points += m
        return g, dg

    def values(self, X: Any) -> np.ndarray:
        """g (m, k) at the rows of X (checked)."""
        return self.evaluate(X)[0]

    def violation(self, X: Any) -> np.ndarray:
        """Per row, ``max_j max(g_j, 0)`` (m,); ``inf`` where g has a NaN (cannot evaluate)."""
        g = self.values(X)
        v = np.maximum(g, 0.0).max(axis=1)
        return np.where(np.isnan(g).any(axis=1), np.inf, v)

    def feasible(self, X: Any) -> np.ndarray:
        """Boolean mask (m,): all g <= 0 (NaN counts as infeasible)."""
        return _feasible(self.values(X))

    # ------------------------------------------------------------------ sampling
    def draw(self, rng: np.random.Generator, n: int, bounds: np.ndarray) -> np.ndarray:
        """``sample(rng, n)`` checked against the box ``bounds`` (d, 2) and the constraints.

        Returns the (n', d) rows, n' <= n (possibly 0).  Raises ValueError when the sampler
        returns the wrong shape, non-finite values, points outside the box or infeasible points.
        """
        d = bounds.shape[0]
        out = self.sample(rng, int(n))
        try:
            X = np.asarray(out, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"{self.name}: sample(rng, {n}) must return a numeric array of shape (n', {d}), "
                f"n' <= {n}; it returned {type(out).__name__}: {exc}"
            ) from None
        if X.ndim == 1 and X.size == 0:
            X = X.reshape(0, d)
        if X.ndim != 2 or X.shape[1] != d or X.shape[0] > n:
            raise ValueError(
                f"{self.name}: sample(rng, {n}) must return an array of shape (n', {d}) with "
                f"n' <= {n}; got shape {X.shape}"
            )
        if X.shape[0] == 0:
            return X
        if not np.all(np.isfinite(X)):
            raise ValueError(f"{self.name}: sample(rng, {n}) returned non-finite values")
        tol = 1e-12 * (bounds[:, 1] - bounds[:, 0])
        outside = ((X < bounds[:, 0] - tol) | (X > bounds[:, 1] + tol)).any(axis=1)
        if outside.any():
            raise ValueError(
                f"{self.name}: sample(rng, {n}) returned points outside the box (rows "
                f"{np.flatnonzero(outside)[:10].tolist()})"
            )
        X = np.clip(X, bounds[:, 0], bounds[:, 1])
        bad = ~self.feasible(X)
        if bad.any():
            raise ValueError(
                f"{self.name}: sample(rng, {n}) returned infeasible points, g > 0 or NaN (rows "
                f"{np.flatnonzero(bad)[:10].tolist()}); the sampler must return feasible points"
            )
        return X


def _feasible(g: np.ndarray) -> np.ndarray:
    """Rows of g (m, k) with every entry <= 0 (NaN compares False: infeasible)."""
    return np.all(g <= 0.0, axis=1)


# ---------------------------------------------------------------------- bands around manifolds
def _h_eval(h: Callable, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """h(X) as values (m, p) and Jacobians (m, p, d), accepting (m,) / (m, d) for p = 1."""
    v, J = h(X)
    v = np.asarray(v, dtype=float)
    J = np.asarray(J, dtype=float)
    m, d = X.shape
    if v.ndim == 1:
        v, J = v[:, None], J.reshape(m, 1, d)
    if v.shape[0] != m or J.shape != (m, v.shape[1], d):
        raise ValueError(
            f"h(X) must return values (m,) or (m, p) and Jacobians (m, d) or (m, p, d) for X of "
            f"shape {X.shape}; got {v.shape} and {J.shape}"
        )
    return v, J


def band_sampler(
    h: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    bounds: Any,
    tol: float,
    *,
    steps: int = 6,
    oversample: int = 4,
    rounds: int = 10,
) -> Callable[[np.random.Generator, int], np.ndarray]:
    """A ``sample(rng, n)`` for the band ``{x in box: ||h(x)|| <= tol}`` around ``h(x) = 0``.

    ``h(X)`` returns the values (m,) or (m, p) and their Jacobians (m, d) or (m, p, d).  Each
    round draws ``oversample * n`` points uniformly in the box; a point already in the band is
    kept as drawn, any other is moved by ``steps`` Gauss-Newton steps
    ``x <- x - J^+ (h(x) - t)`` towards the target value ``t = rho tol h(x0) / ||h(x0)||``
    (``rho`` uniform in [0, 1), drawn per point, so the projected points spread across the band
    rather than piling up on its edge).  Points that end inside the box and the band are kept, in
    draw order, until n are found or after ``rounds`` rounds (then fewer are returned).  Not
    exactly uniform on the band (projection concentrates points where the band is thin in the
    box), but it covers it, and it is deterministic given the generator state.
    """
    bounds = np.asarray(bounds, dtype=float)
    lo, width = bounds[:, 0], bounds[:, 1] - bounds[:, 0]
    tol = float(tol)
    if not (np.isfinite(tol) and tol > 0.0):
        raise ValueError(f"band_sampler: tol must be a finite number > 0, got {tol!r}")

    def sample(rng: np.random.Generator, n: int) -> np.ndarray:
        found: list[np.ndarray] = []
        count = 0
        for _ in range(rounds):
            if count >= n:
                break
            m = max(1, oversample * (n - count))
            X = lo + rng.random((m, lo.size)) * width
            rho = rng.random(m)
            v, J = _h_eval(h, X)
            norm = np.linalg.norm(v, axis=1)
            move = norm > tol
            target = v * (rho * tol / np.maximum(norm, 1e-300))[:, None]
            Y = X[move]
            t = target[move]
            for _ in range(steps):
                if Y.shape[0] == 0:
                    break
                vy, Jy = _h_eval(h, Y)
                r = vy - t
                if r.shape[1] == 1:  # J^+ = J^T / |J|^2 for one equation: no SVD needed
                    jj = np.einsum("mpd,mpd->m", Jy, Jy)
                    Y = Y - Jy[:, 0, :] * (r[:, 0] / np.where(jj > 0.0, jj, np.inf))[:, None]
                else:
                    Y = Y - np.einsum("mdp,mp->md", np.linalg.pinv(Jy), r)
            X = X.copy()
            X[move] = Y
            inside = np.all((X >= bounds[:, 0]) & (X <= bounds[:, 1]), axis=1)
            inside &= np.all(np.isfinite(X), axis=1)
            ok = np.zeros(m, dtype=bool)
            if inside.any():
                vx = _h_eval(h, X[inside])[0]
                ok[inside] = np.linalg.norm(vx, axis=1) <= tol
            keep = X[ok][: n - count]
            found.append(keep)
            count += keep.shape[0]
        return np.vstack(found) if found else np.empty((0, lo.size))

    return sample


def band(
    h: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    bounds: Any,
    tol: float,
    *,
    name: str = "band",
    **sampler_options: Any,
) -> Constraints:
    """Constraints ``||h(x)|| <= tol`` (one smooth inequality) with :func:`band_sampler`.

    g(x) = (||h(x)||^2 - tol^2) / (2 tol), with gradient J^T h / tol: differentiable everywhere
    (also on the manifold, where ||h|| is not), and equal to ||h|| - tol to first order at the
    band's edge.  For a scalar h this is |h| <= tol.
    """
    tol = float(tol)
    if not (np.isfinite(tol) and tol > 0.0):
        raise ValueError(f"band: tol must be a finite number > 0, got {tol!r}")

    def fun(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, J = _h_eval(h, X)
        g = (np.einsum("mp,mp->m", v, v) - tol * tol) / (2.0 * tol)
        dg = np.einsum("mpd,mp->md", J, v) / tol
        return g[:, None], dg[:, None, :]

    return Constraints(fun, band_sampler(h, bounds, tol, **sampler_options), name=name)
