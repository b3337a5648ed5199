"""GP-UCB Bayesian optimisation over a box, ask/tell (PAPER.md, optimiser section; docs/optim.md).

One BO step (``ask``), in normalised coordinates ``u in [0, 1]^d``:

1. the told values are made finite (non-finite ones get a penalty, see :func:`penalised_values`);
2. the GP is refitted (hyperparameters warm-started from the previous ask, evaluations capped);
3. ``restarts`` starts are drawn uniformly in [0, 1]^d with the seeded generator, plus the best
   point so far; all of them climb the UCB ``beta * sigma - mu`` together by a batched projected
   Newton method (:func:`optim.acquisition.maximize_box`);
4. the best end point is returned in the original coordinates.

The first ``n_init`` asks are uniform in the box.

With known ``constraints`` (:class:`optim.Constraints`, docs/optim.md "Known constraints") the
initial design and the restarts come from the caller's feasible sampler, the UCB is maximised
subject to g(x) <= 0 (:func:`optim.acquisition.maximize_constrained`: the best ``polish`` starts
polished by SLSQP in lockstep) and every asked point is checked to be feasible.

Everything that influences an ask - the
history, the generator state and the warm-start hyperparameters - is in :meth:`state`, so a resumed
run continues bit-identically; replaying the same tells with the asks interleaved does too.
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np

from optim.acquisition import maximize_box, maximize_constrained, ucb
from optim.constraints import Constraints
from optim.gp import GaussianProcess
from optim.random_search import BoxOptimizer, _validate_q, validate_constraints

__all__ = ["BayesianOptimizer", "penalised_values"]

_LIES = ("max", "min", "mean", "believer")
#: SLSQP's ftol in the constrained polish (BayesianOptimizer's ``polish_ftol``).
POLISH_FTOL = 1e-9
_CONTROLLER = None  # threadpoolctl controller, created on first use (a few ms), then ~5 us a use


def _blas_threads(threads: int | None) -> contextlib.AbstractContextManager:
    """Context limiting BLAS to ``threads`` threads (None: leave the process setting alone)."""
    global _CONTROLLER
    if threads is None:
        return contextlib.nullcontext()
    if _CONTROLLER is None:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER = ThreadpoolController()
    return _CONTROLLER.limit(limits=threads, user_api="blas")


def penalised_values(y: np.ndarray, margin: float = 0.1) -> np.ndarray:
    """Told values with every non-finite entry replaced by a finite penalty, for the GP fit.

    penalty = max(finite y) + margin * (max(finite y) - min(finite y)); when the finite values have
    no spread the spread is taken as max(|max|, 1).  A failed evaluation is thus modelled as a bit
    worse than the worst success: the GP learns to avoid its neighbourhood without the outlier
    dominating the standardisation.  With no finite value at all every entry becomes 0 (the GP is
    then flat and UCB explores by its sigma term).
    """
    y = np.asarray(y, dtype=float)
    finite = np.isfinite(y)
    if finite.all():
        return y.copy()
    if not finite.any():
        return np.zeros_like(y)
    hi, lo = float(y[finite].max()), float(y[finite].min())
    spread = hi - lo if hi > lo else max(abs(hi), 1.0)
    return np.where(finite, y, hi + margin * spread)


def _positive_int(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class BayesianOptimizer(BoxOptimizer):
    """GP-UCB Bayesian optimisation minimising a black-box function over a box.

    Parameters
    ----------
    bounds:
        Array-like (d, 2) of finite ``[low, high]`` rows, ``low < high``.
    seed:
        Seed of the numpy ``Generator`` used for the initial design and the restarts.
    beta:
        UCB weight: the next point maximises ``beta * sigma(u) - mu(u)`` (paper: 0.01).
    n_init:
        Number of initial points drawn uniformly in the box (paper: 10).
    restarts:
        Number of uniform random starts of the acquisition maximiser (paper: 30).
    ard:
        Per-dimension length scales instead of the paper's single one.
    penalty_margin:
        Margin of the penalty for non-finite values (see :func:`penalised_values`).
    refit_maxfun:
        Likelihood evaluations allowed in each warm-started hyperparameter refit (see
        :class:`optim.GaussianProcess`, ``warm_maxfun``).
    acq_maxiter:
        Accepted quasi-Newton steps allowed per start of the acquisition maximiser.
    blas_threads:
        BLAS threads during an ask (default 1; None leaves the process setting).  The matrices
        are small, so threads cost more than they gain, and the bits of BLAS results can depend
        on the thread count: a fixed count keeps asks reproducible across environments.
    constraints:
        Known constraints g(x) <= 0 with a feasible sampler (:class:`optim.Constraints`), or None
        (default: the box only, exactly the unconstrained optimiser).
    polish:
        With constraints: how many of the best starts (by acquisition value) SLSQP polishes.
    polish_ftol:
        With constraints: SLSQP's ``ftol`` in the polish (on the acquisition scaled to unit
        curvature, :func:`optim.acquisition.maximize_constrained`).
    min_distance:
        Smallest distance (Euclidean, in unit coordinates of the box) of a proposal from every
        told or pending point; 0 (default, the paper's algorithm) allows repeats.  A function
        evaluated without noise teaches nothing when asked again, yet with a small ``beta`` the
        UCB's maximum sits on the incumbent once the GP has converged there.  With
        ``min_distance > 0`` the proposal is the best local maximum of the acquisition (over the
        starts and their end points) at least that far from the data; if there is none, a
        fresh draw (uniform, or the feasible sampler).
    """

    kind = "BayesianOptimizer"

    def __init__(
        self,
        bounds: Any,
        seed: int = 0,
        beta: float = 0.01,
        n_init: int = 10,
        restarts: int = 30,
        *,
        ard: bool = False,
        penalty_margin: float = 0.1,
        refit_maxfun: int = 2,
        acq_maxiter: int = 12,
        blas_threads: int | None = 1,
        constraints: Constraints | None = None,
        polish: int = 4,
        polish_ftol: float = POLISH_FTOL,
        min_distance: float = 0.0,
    ) -> None:
        super().__init__(bounds, seed)
        self.constraints = validate_constraints(constraints)
        self.polish = _positive_int("polish", polish)
        if isinstance(polish_ftol, bool) or not (
            isinstance(polish_ftol, (int, float)) and math.isfinite(polish_ftol) and polish_ftol > 0
        ):
            raise ValueError(f"polish_ftol must be a finite number > 0, got {polish_ftol!r}")
        self.polish_ftol = float(polish_ftol)
        if (
            isinstance(beta, bool)
            or not isinstance(beta, (int, float))
            or not (math.isfinite(beta) and beta >= 0.0)
        ):
            raise ValueError(f"beta must be a finite number >= 0, got {beta!r}")
        if not (
            isinstance(penalty_margin, (int, float))
            and math.isfinite(penalty_margin)
            and penalty_margin >= 0.0
        ):
            raise ValueError(f"penalty_margin must be a finite number >= 0, got {penalty_margin!r}")
        if isinstance(min_distance, bool) or not (
            isinstance(min_distance, (int, float))
            and math.isfinite(min_distance)
            and min_distance >= 0.0
        ):
            raise ValueError(f"min_distance must be a finite number >= 0, got {min_distance!r}")
        self.min_distance = float(min_distance)
        self.beta = float(beta)
        self.n_init = _positive_int("n_init", n_init)
        self.restarts = _positive_int("restarts", restarts)
        self.ard = bool(ard)
        self.penalty_margin = float(penalty_margin)
        self.refit_maxfun = _positive_int("refit_maxfun", refit_maxfun)
        self.acq_maxiter = _positive_int("acq_maxiter", acq_maxiter)
        self.blas_threads = (
            None if blas_threads is None else _positive_int("blas_threads", blas_threads)
        )
        self.gp = GaussianProcess(ard=self.ard, warm_maxfun=self.refit_maxfun)
        self.last_ask_info: dict = {}

    # ------------------------------------------------------------------ ask
    def ask(self) -> np.ndarray:
        """Next point to evaluate (d,), in the original coordinates."""
        return self.ask_batch(1)[0]

    def ask_batch(self, q: int, lie: str = "max") -> np.ndarray:
        """q points to evaluate together (q, d); ``ask_batch(1)`` is exactly ``ask()``.

        Method: constant liar (Ginsbourger et al. 2010).  The GP is fitted once, on the told
        data; after each proposal it is conditioned - same hyperparameters, no refit - on all
        pending proposals with a fantasy value, and the next proposal maximises UCB under that GP.
        ``lie`` chooses the fantasy: ``"max"`` (default) the worst penalised value told so far,
        which pushes the next points away from the pending ones; ``"min"`` / ``"mean"`` the best /
        mean told value; ``"believer"`` the GP mean at the point (kriging believer).  Proposals
        are uniform while fewer than ``n_init`` points are told or pending (as in :meth:`ask`),
        and they count as pending for the proposals after them.  With constraints the design
        proposals of one call come from one ``sample`` call, and every proposal is feasible.
        """
        q = _validate_q(q)
        if lie not in _LIES:
            raise ValueError(f"lie must be one of {_LIES}, got {lie!r}")
        with _blas_threads(self.blas_threads):
            return self._propose(q, lie)

    def _propose(self, q: int, lie: str) -> np.ndarray:
        out = np.empty((q, self.dim))
        base = None  # the GP fitted on the told data
        pending: list[np.ndarray] = []
        n_design = q if self.n_told == 0 else min(q, max(0, self.n_init - self.n_told))
        design = None
        if self.constraints is not None and n_design:
            # the initial design (of this call) from the feasible sampler, in one call
            design = self._feasible_draw(n_design)
        for j in range(q):
            if design is not None and j < n_design:
                # the sampler's point itself (a round trip through u could move it by an ulp)
                pending.append(self._to_unit(design[j]))
                out[j] = design[j]
                continue
            if self.n_told + j < self.n_init or self.n_told == 0:
                u = self._rng.random(self.dim)
            else:
                if base is None:
                    base, yfit = self._fit()
                gp = base
                if pending:
                    gp = base.condition_on(
                        np.vstack([self._unit_X(), pending]),
                        np.concatenate([yfit, self._fantasies(base, yfit, np.array(pending), lie)]),
                    )
                u = self._maximize(gp, pending)
            pending.append(u)
            out[j] = self._from_unit(u)
        return out

    @staticmethod
    def _fantasies(
        gp: GaussianProcess, yfit: np.ndarray, pending: np.ndarray, lie: str
    ) -> np.ndarray:
        """Fantasy values of the pending proposals (original units)."""
        if lie == "believer":
            # conditioning on (x, mean(x)) leaves the mean unchanged, so the mean of the GP on the
            # told data is the sequential kriging-believer value as well
            return gp.predict(pending)
        value = {"max": yfit.max(), "min": yfit.min(), "mean": yfit.mean()}[lie]
        return np.full(pending.shape[0], float(value))

    def _unit_X(self) -> np.ndarray:
        return self._to_unit(self._X)

    def _fit(self) -> tuple[GaussianProcess, np.ndarray]:
        """Refit the GP on the (penalised) history in unit coordinates; warm start from last ask."""
        self._yfit = penalised_values(self._y, self.penalty_margin)
        self.gp.fit(self._unit_X(), self._yfit)
        self.last_ask_info = {"fit": dict(self.gp.fit_info_)}
        return self.gp, self._yfit

    def _admissible(self, pending: list[np.ndarray]) -> Any:
        """Mask of the unit points a proposal may be: at least ``min_distance`` from every told
        and pending point, and passing the constraints' ``exact`` check; None if neither
        applies."""
        exact = None if self.constraints is None else self.constraints.exact
        if self.min_distance <= 0.0 and exact is None:
            return None
        taken = self._unit_X()
        if pending:
            taken = np.vstack([taken, pending])
        r2 = self.min_distance**2

        def admissible(U: np.ndarray) -> np.ndarray:
            ok = np.ones(U.shape[0], dtype=bool)
            if r2 > 0.0 and taken.shape[0]:
                d2 = ((U[:, None, :] - taken[None, :, :]) ** 2).sum(axis=2)
                ok = d2.min(axis=1) >= r2
            if exact is not None and ok.any():
                ok[ok] = np.asarray(exact(self._from_unit(U[ok])), dtype=bool)
            return ok

        return admissible

    def _maximize(self, gp: GaussianProcess, pending: list[np.ndarray]) -> np.ndarray:
        """argmax of UCB under ``gp``: ``restarts`` uniform starts plus the incumbent, batched."""
        beta = self.beta
        admissible = self._admissible(pending)

        def acq(u: np.ndarray, order: int) -> Any:
            return ucb(gp, u, beta, order=order, exact_hessian=False)

        if self.constraints is not None:
            return self._maximize_constrained(acq, self._best_unit(), admissible)
        starts = self._rng.random((self.restarts, self.dim))
        best = self._best_unit()
        if best is not None:
            starts = np.vstack([starts, best])
        res = maximize_box(acq, starts, maxiter=self.acq_maxiter)
        values = res.value
        if admissible is not None:
            values = np.where(admissible(res.x), values, -np.inf)
            if not np.isfinite(values).any():  # every local maximum is a repeat: a fresh draw
                self.last_ask_info["acquisition"] = {"source": "fresh draw (repeats only)"}
                return self._rng.random(self.dim)
        i = int(np.argmax(values))
        self.last_ask_info["acquisition"] = {
            "value": float(res.value[i]),
            "n_evals": int(res.n_evals),
            "iterations": int(res.n_iter.sum()),
            "converged": int(res.converged.sum()),
        }
        return res.x[i].copy()

    def _unit_constraints(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """g and its Jacobian w.r.t. the unit coordinates at the rows of U (m, d)."""
        g, dg = self.constraints.evaluate(self._from_unit(U))
        return g, dg * self._width

    def _maximize_constrained(
        self, acq: Any, best: np.ndarray | None, admissible: Any = None
    ) -> np.ndarray:
        """argmax of UCB subject to the constraints, from sampled starts (+ the incumbent).

        The ``restarts`` starts come from the sampler (replacing the uniform draws); the
        incumbent joins them when it is feasible.  See :func:`maximize_constrained` for the
        solve and the fallback rule; the result is re-checked here.
        """
        starts = self._to_unit(self.constraints.draw(self._rng, self.restarts, self.bounds))
        if best is not None:
            starts = np.vstack([starts, best])
        starts = np.clip(starts, 0.0, 1.0)
        # feasible as the optimiser will return them (x -> u -> x may move a point by an ulp;
        # an infeasible incumbent is no start)
        starts = starts[self._feasible_unit(starts)]
        if starts.shape[0] == 0:
            raise ValueError(
                f"{self.constraints.name}: sample(rng, {self.restarts}) returned no point and "
                "no feasible point has been told: no feasible start for the acquisition"
            )
        res = maximize_constrained(
            lambda u, order: acq(u, order), self._unit_constraints, starts, polish=self.polish,
            ftol=self.polish_ftol,
            admissible=admissible,
        )
        if res is None:  # every start repeats a told point: the best admissible fresh draw
            return self._fresh_feasible(acq, admissible)
        u = np.clip(res.x, 0.0, 1.0)
        source = res.source
        if not self._feasible_unit(u[None, :])[0]:
            # only possible if fun is not deterministic (e.g. warm-start state changing its
            # bits): fall back to the best start, by acquisition value, that is still feasible
            ok = self._feasible_unit(starts)
            if not ok.any():
                raise ValueError(
                    f"{self.constraints.name}: fun is not deterministic - points it called "
                    "feasible are infeasible when evaluated again"
                )
            cand = starts[ok]
            u = cand[int(np.argmax(acq(cand, 0)))].copy()
            source = "start (re-check)"
        self.last_ask_info["acquisition"] = {
            "value": float(res.value),
            "n_evals": int(res.n_evals),
            "rounds": int(res.n_rounds),
            "source": source,
            "n_starts": int(starts.shape[0]),
            "n_polished": int(res.n_polished),
            "n_infeasible_ends": int(res.n_infeasible_ends),
        }
        return u

    def _fresh_feasible(self, acq: Any, admissible: Any) -> np.ndarray:
        """min_distance fallback under constraints: ``restarts`` fresh draws of the sampler, the
        best by acquisition of those far enough from the data (of all, if none is: a sampler
        that only offers told points leaves no choice)."""
        cand = np.clip(self._to_unit(self._feasible_draw(self.restarts)), 0.0, 1.0)
        cand = cand[self._feasible_unit(cand)]
        if cand.shape[0] == 0:
            raise ValueError(f"{self.constraints.name}: no sampled point is feasible")
        ok = admissible(cand)
        pick = cand[ok] if ok.any() else cand
        self.last_ask_info["acquisition"] = {
            "source": "fresh draw" if ok.any() else "fresh draw (a repeat: none admissible)"}
        return pick[int(np.argmax(acq(pick, 0)))].copy()

    def _feasible_unit(self, U: np.ndarray) -> np.ndarray:
        """Feasibility mask of unit points, evaluated at exactly the x an ask would return."""
        return self.constraints.feasible(self._from_unit(U))

    def _best_unit(self) -> np.ndarray | None:
        x = self.best_x
        return None if x is None else np.clip(self._to_unit(x), 0.0, 1.0)

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        """JSON-serialisable snapshot: settings, history, generator state, warm-start theta."""
        st = self._base_state()
        st.update(
            beta=self.beta,
            n_init=self.n_init,
            restarts=self.restarts,
            ard=self.ard,
            min_distance=self.min_distance,
            penalty_margin=self.penalty_margin,
            refit_maxfun=self.refit_maxfun,
            acq_maxiter=self.acq_maxiter,
            blas_threads=self.blas_threads,
            theta=None if self.gp.theta_ is None else [float(v) for v in self.gp.theta_],
            step_scale=float(self.gp.step_scale_),
            gp_cache_rows=self.gp.cache_size_,
        )
        if self.constraints is not None:
            st.update(constraints=self.constraints.name, polish=self.polish,
                      polish_ftol=self.polish_ftol)
        return st

    @classmethod
    def from_state(
        cls, state: dict, constraints: Constraints | None = None
    ) -> BayesianOptimizer:
        """Rebuild an optimiser from :meth:`state`; its subsequent asks are bit-identical.

        A state made with constraints needs the same constraints again (checked by name; the
        callbacks themselves cannot be stored), one made without refuses them.
        """
        cls._check_state(state, constraints)
        opt = cls(
            state["bounds"],
            seed=state["seed"],
            beta=state["beta"],
            n_init=state["n_init"],
            restarts=state["restarts"],
            ard=state["ard"],
            penalty_margin=state["penalty_margin"],
            refit_maxfun=state["refit_maxfun"],
            acq_maxiter=state["acq_maxiter"],
            blas_threads=state["blas_threads"],
            constraints=constraints,
            polish=state.get("polish", 4),
            # states written before the option existed polished with ftol 1e-9
            polish_ftol=state.get("polish_ftol", 1e-9),
            min_distance=state.get("min_distance", 0.0),
        )
        opt._restore_base(state)
        if state["theta"] is not None:
            opt.gp.theta_ = np.array(state["theta"], dtype=float)
        opt.gp.step_scale_ = float(state["step_scale"])
        rows = state["gp_cache_rows"]
        if rows is not None:
            # the factorisation the last fit left for the next one to extend, recomputed exactly
            # (with the BLAS thread count of the asks: the bits may depend on it)
            with _blas_threads(opt.blas_threads):
                opt.gp.rebuild_cache(
                    opt._to_unit(opt._X[:rows]),
                    penalised_values(opt._y[:rows], opt.penalty_margin),
                    opt.gp.theta_,
                )
        return opt
