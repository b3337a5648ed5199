"""The stimulations that fulfil a task: the rest hand on the bar (or on the point).

The point-to-manifold task asks that the hand come to rest with x = x* (PAPER.md); under a held
stimulation u the arm comes to rest at hand_rest(u) (:mod:`arm26.rest`), so the task's feasible
set is

    bar:    { u in [0, 1]^n : |x_rest(u) - x*| <= tol }          (a band around a 5-D manifold)
    point:  { u in [0, 1]^n : |hand_rest(u) - target| <= tol }  (a tube around a 4-D manifold)

where the rest posture must be a stable, physical, converged one. :class:`FeasibleSet` gives

* ``constraint(U)``: inequalities g(u) <= 0 with their gradients (for ``optim.Constraints``);
* ``project(u)``: the nearest-in-practice u' in the box on the manifold (|miss| <= 1e-6 m),
  by minimum-norm Gauss-Newton steps on the free coordinates (box bounds kept active);
* ``sample(rng, n)``: feasible points spread over the set: uniform u in the box, projected
  (docs/model.md measures how uniform that is against exact rejection sampling);
* ``heights()``: the range of heights z at which the arm can rest on the bar.

Every solution is checked by the continuation map (the basin the movement ends in), so a
point is only called feasible if the movement from the relaxed start comes to rest there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy.optimize import minimize

from .model import ArmModel
from .rest import RestPostures, local_rest_hands, rest_posture, rest_postures
from .tasks import PointToManifold, PointToPoint

__all__ = ["FeasibleSet", "Projection", "TaskConstraint", "feasible_set", "DEFAULT_TOL"]

#: Default task tolerance [m]: the rest hand within 5 mm of the bar (or the point).
DEFAULT_TOL = 0.005
#: A projection meets the target this closely [m].
PROJECTION_TOL = 1e-6
#: Latest evaluations of an ask kept as warm starts of the next ones.
RECENT = 16
#: Answers of TaskConstraint.exact kept (pool points and recent candidates).
EXACT_MEMO = 4096
#: The optimiser's constraints hold this far inside the tolerance band [m].
MARGIN = 1e-6


@dataclass(frozen=True)
class Projection:
    """Result of :meth:`FeasibleSet.project`.

    Attributes:
        u: the projected stimulation (the input if it failed).
        success: the rest hand meets the target within ``PROJECTION_TOL`` and is the rest
            posture the movement from the relaxed start reaches.
        miss: the remaining signed miss (bar: x_rest - x*; point: the distance) [m].
        hand: the rest hand (x, z) [m].
        q: the rest posture [rad].
        distance: |u' - u|.
        iterations: Gauss-Newton iterations.
        message: why it failed ("" on success).
    """

    u: np.ndarray
    success: bool
    miss: float
    hand: np.ndarray
    q: np.ndarray
    distance: float
    iterations: int
    message: str = ""


class FeasibleSet:
    """The stimulations whose rest posture fulfils a task within ``tol`` (module docstring).

    Args:
        model: the arm.
        task: a :class:`~arm26.tasks.PointToManifold` (the bar) or
            :class:`~arm26.tasks.PointToPoint`.
        tol: the tolerance on the rest hand [m] (> 0).

    Raises:
        ValueError: tol <= 0 or not finite, or an unknown task.
    """

    def __init__(self, model: ArmModel, task, tol: float = DEFAULT_TOL):
        tol = float(tol)
        if not (math.isfinite(tol) and tol > 0.0):
            raise ValueError(f"tol must be a positive distance [m], got {tol!r}")
        if isinstance(task, PointToManifold):
            self.kind = "bar"
            self.target = np.array([task.bar_x])
        elif isinstance(task, PointToPoint):
            self.kind = "point"
            self.target = np.asarray(task.target, dtype=float)
        else:
            raise ValueError(f"no feasible set for task {task!r}")
        self.model = model
        self.task = task
        self.tol = tol
        self.n = model.n_muscles
        self._target = np.ascontiguousarray(np.resize(np.asarray(self.target, float), 2))

    # -- the miss and its gradient -------------------------------------------------------------

    def _miss(self, R: RestPostures) -> tuple[np.ndarray, np.ndarray]:
        return self._miss_from_hands(R.hand, R.dhand_du, R.ok)

    def _miss_from_hands(self, hand, dhand, ok) -> tuple[np.ndarray, np.ndarray]:
        """Signed miss c (m, k) and dc/du (m, k, n); NaN where the rest posture is not ok."""
        if self.kind == "bar":
            c = hand[:, :1] - self.target
            dc = dhand[:, :1, :]
        else:
            c = hand - self.target
            dc = dhand
        return (np.where(ok[:, None], c, np.nan), np.where(ok[:, None, None], dc, np.nan))

    def miss(self, U, q_init=None) -> np.ndarray:
        """The rest hand's miss per stimulation (bar: signed x_rest - x*; point: distance) [m];
        NaN where no stable rest posture was found."""
        R = rest_postures(self.model, U, q_init=q_init)
        c, _ = self._miss(R)
        return c[:, 0] if self.kind == "bar" else np.linalg.norm(c, axis=1)

    def constraint(self, U, q_init=None) -> tuple[np.ndarray, np.ndarray]:
        """Inequalities g(u) <= 0 (feasible) and their gradients, for ``optim.Constraints``.

        Bar: g = (c - tol, -c - tol) with c = x_rest - x*. Point: g = (|c|^2 - tol^2) / tol
        (smooth at c = 0). Returns (g (m, k), dg (m, k, n)); rows whose rest posture is not a
        stable physical one are NaN (infeasible).
        """
        U = np.atleast_2d(np.asarray(U, dtype=float))
        R = rest_postures(self.model, U, q_init=q_init)
        return self._constraint_from(R)

    def _constraint_from(self, R: RestPostures) -> tuple[np.ndarray, np.ndarray]:
        return self._constraint_from_hands(R.hand, R.dhand_du, R.ok)

    def _constraint_from_hands(self, hand, dhand, ok, margin: float = 0.0
                               ) -> tuple[np.ndarray, np.ndarray]:
        """g + margin and dg from the rest hands (m, 2), their derivatives (m, 2, n) and the
        ok flags (NaN rows where not ok): one compiled pass (the optimiser calls it per u)."""
        return _task_rows(self.kind == "bar", np.ascontiguousarray(hand, dtype=float),
                          np.ascontiguousarray(dhand, dtype=float),
                          np.ascontiguousarray(ok, dtype=np.bool_), self._target,
                          float(self.tol), float(self.tol) ** 2, float(margin))

    def feasible(self, U) -> np.ndarray:
        """Boolean mask: the continuation rest posture of each u fulfils the task."""
        g, _ = self.constraint(U)
        return np.all(g <= 0.0, axis=1)

    # -- projection ----------------------------------------------------------------------------

    def project(self, u, *, max_iter: int = 40, max_step: float = 0.25, rounds: int = 3
                ) -> Projection:
        """Move u to a nearby u' in the box whose rest hand meets the target (within 1e-6 m).

        Minimum-norm Gauss-Newton steps u <- u - A^T (A A^T)^{-1} c on the coordinates not held
        at a bound (A = dc/du by the implicit function theorem), each step at most
        ``max_step`` long; the rest posture is tracked by local solves from the previous one,
        and the result is checked against the continuation map from the relaxed start (if the
        movement ends in another rest posture, the steps continue from that one, at most
        ``rounds`` times).
        """
        u = np.asarray(u, dtype=float)
        if u.shape != (self.n,) or not np.all(np.isfinite(u)):
            raise ValueError(f"u must be {self.n} finite values, got {u!r}")
        if u.min() < 0.0 or u.max() > 1.0:
            raise ValueError(f"u must lie in [0, 1], got values in [{u.min():g}, {u.max():g}]")
        x = u.copy()
        r = rest_posture(self.model, x)
        message = ""
        total = 0
        success = False
        for _round in range(rounds):
            x, r, it, message = self._newton(x, r, max_iter, max_step)
            total += it
            if message:
                break
            # the movement from the relaxed start must end in the tracked rest posture; where
            # the stimulation is multistable it may end in another one: continue from there
            check = rest_posture(self.model, x)
            if check.ok and np.allclose(check.q, r.q, atol=1e-7):
                success = True
                break
            r = check
            message = ("the projected stimulation's movement ends in another rest posture "
                       f"(hand {np.round(check.hand, 4)} m)")
        c = self._miss_one(r)[0] if r.ok else np.array([np.nan])
        success = success and bool(np.all(np.abs(c) <= PROJECTION_TOL))
        miss = float(c[0]) if self.kind == "bar" else float(np.linalg.norm(c))
        return Projection(u=x if success else u.copy(), success=success, miss=miss,
                          hand=r.hand.copy(), q=r.q.copy(), distance=float(np.linalg.norm(x - u)),
                          iterations=total, message="" if success else message)

    def _newton(self, x, r, max_iter, max_step):
        """Gauss-Newton on the miss, tracking the rest posture by local solves."""
        for it in range(max_iter + 1):
            if not r.ok:
                return x, r, it, "no stable rest posture on the way"
            c, A = self._miss_one(r)
            if np.all(np.abs(c) <= 0.5 * PROJECTION_TOL):
                return x, r, it, ""
            if it == max_iter:
                return x, r, it, (f"no convergence in {max_iter} iterations "
                                  f"(miss {np.abs(c).max():.3g} m)")
            step = _min_norm_step(A, c, x)
            if step is None:
                return x, r, it, ("the target is out of reach from here "
                                  "(every coordinate at a bound)")
            norm = np.linalg.norm(step)
            if norm > max_step:
                step *= max_step / norm
            x = np.clip(x + step, 0.0, 1.0)
            r = rest_posture(self.model, x, q_init=r.q)
        return x, r, max_iter, ""

    def _miss_one(self, r) -> tuple[np.ndarray, np.ndarray]:
        if self.kind == "bar":
            return r.hand[:1] - self.target, r.dhand_du[:1]
        return r.hand - self.target, r.dhand_du

    # -- sampling ------------------------------------------------------------------------------

    def sample(self, rng: np.random.Generator, n: int, *, max_tries: int | None = None
               ) -> np.ndarray:
        """n feasible stimulations: uniform draws in the box, each projected onto the manifold
        (rows that cannot be projected are redrawn; at most ``max_tries`` draws, default
        20 n). Returns fewer rows only if the draws run out. Deterministic given rng."""
        n = int(n)
        tries = 20 * n if max_tries is None else int(max_tries)
        out = []
        for k in range(tries):
            if len(out) >= n or (k >= max(2 * n, 16) and not out):
                break  # enough, or nothing found in many draws: the target is out of reach
            p = self.project(rng.uniform(0.0, 1.0, self.n))
            if p.success:
                out.append(p.u)
        return np.array(out).reshape(-1, self.n)

    # -- the reachable heights on the bar --------------------------------------------------------

    def heights(self, rng: np.random.Generator | None = None, starts: int = 8
                ) -> tuple[float, float, np.ndarray, np.ndarray]:
        """Lowest and highest rest height z on the bar for u in the box (bar task only).

        Maximises and minimises z_rest(u) subject to x_rest(u) = x* (SLSQP with the implicit-
        function gradients) from ``starts`` projected random stimulations each way, and checks
        each optimum with the continuation map. Returns (z_min, z_max, u_min, u_max).
        """
        if self.kind != "bar":
            raise ValueError("heights() is defined for the bar task only")
        rng = np.random.default_rng(0) if rng is None else rng
        seeds = self.sample(rng, starts)
        if not len(seeds):
            raise ValueError(_unreachable_message(self))
        best = {}
        for sign in (1.0, -1.0):  # +1: lowest z, -1: highest z
            found = []
            for u0 in seeds:
                u_opt = self._extreme_height(u0, sign)
                p = self.project(u_opt)
                if p.success:
                    found.append((sign * p.hand[1], p.u, p.hand[1]))
            found.sort(key=lambda t: t[0])
            best[sign] = found[0]
        return best[1.0][2], best[-1.0][2], best[1.0][1], best[-1.0][1]

    def _extreme_height(self, u0: np.ndarray, sign: float) -> np.ndarray:
        cache: dict[bytes, object] = {}
        state = {"q": rest_posture(self.model, u0).q}

        def rest(u):
            key = u.tobytes()
            if key not in cache:
                r = rest_posture(self.model, np.clip(u, 0.0, 1.0), q_init=state["q"])
                if r.ok:
                    state["q"] = r.q
                cache[key] = r
            return cache[key]

        def fun(u):
            r = rest(u)
            return sign * r.hand[1] if r.ok else 1.0

        def jac(u):
            r = rest(u)
            return sign * r.dhand_du[1] if r.ok else np.zeros(self.n)

        def con(u):
            r = rest(u)
            return r.hand[0] - self.target[0] if r.ok else 1.0

        def con_jac(u):
            r = rest(u)
            return r.dhand_du[0] if r.ok else np.zeros(self.n)

        res = minimize(fun, u0, jac=jac, method="SLSQP", bounds=[(0.0, 1.0)] * self.n,
                       constraints=[{"type": "eq", "fun": con, "jac": con_jac}],
                       options={"maxiter": 100, "ftol": 1e-10})
        return np.clip(res.x, 0.0, 1.0)


def _min_norm_step(A: np.ndarray, c: np.ndarray, x: np.ndarray) -> np.ndarray | None:
    """Minimum-norm step with A step = -c on the coordinates not pushed against a bound."""
    free = np.ones(x.shape[0], dtype=bool)
    for _ in range(x.shape[0]):
        Af = A[:, free]
        if Af.shape[1] < A.shape[0]:
            return None
        step_f = -Af.T @ np.linalg.lstsq(Af @ Af.T, c, rcond=None)[0]
        step = np.zeros_like(x)
        step[free] = step_f
        blocked = free & (((x <= 0.0) & (step < 0.0)) | ((x >= 1.0) & (step > 0.0)))
        if not blocked.any():
            return step
        free &= ~blocked
    return None


def feasible_set(model: ArmModel, task, tol: float = DEFAULT_TOL) -> FeasibleSet:
    """The :class:`FeasibleSet` of ``task`` for ``model`` within ``tol`` metres."""
    return FeasibleSet(model, task, tol)


@numba.njit(cache=True, error_model="numpy")
def _task_rows(bar, hand, dhand, ok, target, tol, tol2, margin):
    """The constraint rows of FeasibleSet.constraint from the rest hands: bar g = (c - tol,
    -c - tol) with c = x - x*, point g = (|c|^2 - tol^2) / tol; margin added to g, NaN rows
    where the rest posture is not ok."""
    m, n = dhand.shape[0], dhand.shape[2]
    k = 2 if bar else 1
    g = np.empty((m, k))
    dg = np.empty((m, k, n))
    for i in range(m):
        if not ok[i]:
            g[i, :] = np.nan
            dg[i, :, :] = np.nan
            continue
        if bar:
            c = hand[i, 0] - target[0]
            g[i, 0] = (c - tol) + margin
            g[i, 1] = (-c - tol) + margin
            for j in range(n):
                dg[i, 0, j] = dhand[i, 0, j]
                dg[i, 1, j] = -dhand[i, 0, j]
        else:
            c0 = hand[i, 0] - target[0]
            c1 = hand[i, 1] - target[1]
            g[i, 0] = (c0 * c0 + c1 * c1 - tol2) / tol + margin
            for j in range(n):
                dg[i, 0, j] = 2.0 * (c0 * dhand[i, 0, j] + c1 * dhand[i, 1, j]) / tol
    return g, dg


class _Recent:
    """The latest RECENT solutions of an ask (stimulation, rest posture, dq/du), oldest first,
    as contiguous views of preallocated buffers (a window that slides along them)."""

    def __init__(self, n: int, cap: int = 8 * RECENT):
        self.u = np.empty((cap, n))
        self.q = np.empty((cap, 2))
        self.dq = np.empty((cap, 2, n))
        self.start = self.count = 0

    def views(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, b = self.start, self.start + self.count
        return self.u[a:b], self.q[a:b], self.dq[a:b]

    def push(self, U, Q, D) -> None:
        """Append rows, keeping the last RECENT (as vstack([old, new])[-RECENT:] would)."""
        m = len(U)
        if m >= RECENT:
            self.u[:RECENT], self.q[:RECENT] = U[-RECENT:], Q[-RECENT:]
            self.dq[:RECENT] = D[-RECENT:]
            self.start, self.count = 0, RECENT
            return
        if self.start + self.count + m > len(self.u):  # slide the window back to the front
            a, b = self.start, self.start + self.count
            self.u[:self.count], self.q[:self.count] = self.u[a:b].copy(), self.q[a:b].copy()
            self.dq[:self.count] = self.dq[a:b].copy()
            self.start = 0
        e = self.start + self.count
        self.u[e:e + m], self.q[e:e + m], self.dq[e:e + m] = U, Q, D
        self.count += m
        if self.count > RECENT:
            self.start += self.count - RECENT
            self.count = RECENT


_POOLS: dict[tuple, tuple[np.ndarray, RestPostures]] = {}


class TaskConstraint:
    """The feasible set in the shape the optimisers take (``optim.Constraints(fun, sample)``).

    * ``fun(X)``: the inequalities of :meth:`FeasibleSet.constraint`. Each rest posture is
      solved locally from the continuation rest posture of the nearest *anchor* (the points of
      the pool and every stimulation told so far), so a call costs a few local solves per row
      and its result depends only on X and the anchors, never on the order of calls.
    * ``sample(rng, n)``: with ``fresh=False`` (BO: the initial design and the restarts of
      the acquisition) n distinct rows of a pool of feasible points, drawn once from the seed;
      with ``fresh=True`` (random testing) n new projected samples.
    * ``exact(X)``: feasibility by the map from the start posture, which every proposal must
      pass (``fun`` can disagree where u is multistable).
    * ``verify(u)``: the continuation map's verdict (the basin the movement ends in) and rest
      posture, for the point actually simulated.

    Args:
        fs: the feasible set.
        seed: seed of the pool.
        pool_size: number of pool points.
        fresh: draw new samples instead of pool rows.
    """

    def __init__(self, fs: FeasibleSet, seed: int = 0, pool_size: int = 64,
                 fresh: bool = False):
        self.fs = fs
        self.seed = int(seed)
        self.pool_size = int(pool_size)
        self.fresh = bool(fresh)
        self._pool: np.ndarray | None = None
        self._n_replaced = 0
        self._exact: dict[bytes, bool] = {}
        self._anchor_u = np.zeros((0, fs.n))
        self._anchor_q = np.zeros((0, 2))
        self._anchor_dq = np.zeros((0, 2, fs.n))
        self.begin_ask()

    @property
    def pool(self) -> np.ndarray:
        if self._pool is None:
            key = (self.fs.model.sha256, self.fs.kind, tuple(self.fs.target), self.fs.tol,
                   self.seed, self.pool_size)
            if key not in _POOLS:  # a pure function of the key: computed once per process
                rng = np.random.default_rng([self.seed, 0x7EA5])
                S = self.fs.sample(rng, self.pool_size)
                if not len(S):
                    raise ValueError(_unreachable_message(self.fs, reach=True))
                _POOLS[key] = (S, rest_postures(self.fs.model, S))
            pool, rest = _POOLS[key]
            self._pool = pool.copy()  # told rows get replaced (add_told): this run's own copy
            self.add_anchors(self._pool, rest)
        return self._pool

    def add_anchors(self, U, rest: RestPostures | None = None) -> None:
        """Stimulations (and their continuation rest postures, computed if not given) that
        seed the local solves of ``fun``."""
        if self._pool is None:  # the pool comes first, whatever the order of calls
            _ = self.pool
        U = np.atleast_2d(np.asarray(U, dtype=float))
        R = rest_postures(self.fs.model, U) if rest is None else rest
        self._anchor_u = np.vstack([self._anchor_u, U])
        self._anchor_q = np.vstack([self._anchor_q, np.atleast_2d(R.q)])
        dq = np.asarray(R.dq_du).reshape(-1, 2, self.fs.n)
        self._anchor_dq = np.concatenate([self._anchor_dq, np.nan_to_num(dq)])

    def add_told(self, U, rest: RestPostures | None = None) -> None:
        """Stimulations the optimiser was told, in order: anchors of ``fun``, and a pool row
        among them is replaced by a fresh projected sample. So the sampler never offers a
        point already run: with ``min_distance`` every start and fallback draw of the
        acquisition stays admissible (with a fixed pool, once its rows had been run, BO
        re-proposed them: 97-410 repeats per run of the task-mode study, docs/optim.md).
        Deterministic in the sequence of told points, so a resumed run replaces the same rows."""
        U = np.atleast_2d(np.asarray(U, dtype=float))
        self.add_anchors(U, rest)
        if self.fresh:
            return
        for u in U:
            for i in np.flatnonzero(np.all(self._pool == u, axis=1)):
                self._replace(int(i))

    def _replace(self, i: int) -> None:
        for _ in range(8):  # a projection can fail (no stable posture near): try another draw
            self._n_replaced += 1
            rng = np.random.default_rng([self.seed, 0x7EA5, self._n_replaced])
            S = self.fs.sample(rng, 1)
            if len(S):
                self._pool[i] = S[0]
                self.add_anchors(S)
                return

    def begin_ask(self) -> None:
        """Forget the solutions of the previous ask's evaluations (call before every ask):
        within an ask each evaluation also warm-starts from the latest ones (an SLSQP iterate
        is close to the one before), and this keeps an ask's results the same whether the run
        was resumed before it or not."""
        self._recent = _Recent(self.fs.n)
        self._memo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def fun(self, X) -> tuple[np.ndarray, np.ndarray]:
        X = np.clip(np.atleast_2d(np.asarray(X, dtype=float)), 0.0, 1.0)
        # within an ask a point evaluated again gets the same answer (a warm start from other
        # solutions could land in another basin of a multistable u)
        keys = [x.tobytes() for x in X]
        memo = self._memo
        todo = [i for i, k in enumerate(keys) if k not in memo]
        if len(todo) == len(keys):  # all new (the usual case: one new u per call)
            g, dg = self._evaluate(X)
            for i, k in enumerate(keys):
                memo[k] = (g[i], dg[i])
            return g.copy(), dg.copy()
        if todo:
            g, dg = self._evaluate(X[todo])
            for j, i in enumerate(todo):
                memo[keys[i]] = (g[j], dg[j])
        return (np.array([memo[k][0] for k in keys]), np.array([memo[k][1] for k in keys]))

    def _evaluate(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _ = self.pool
        # from the first-order prediction of the nearest known solution (anchors, then the
        # recent solutions of this ask; its implicit-function derivative), kept only where it
        # is a small step: searched and solved in one compiled call
        hand, dh, ok, q, dq = local_rest_hands(
            self.fs.model, X, known=((self._anchor_u, self._anchor_q, self._anchor_dq),
                                     self._recent.views()),
            max_prediction=0.2)
        if ok.all():
            self._recent.push(X, q, dq)
        else:
            self._recent.push(X[ok], q[ok], dq[ok])
        # 1 um inside the band: the asked point's rest posture, solved afresh from the start
        # posture (to ~1e-9 m of this local solve), then still lies within tol
        return self.fs._constraint_from_hands(hand, dh, ok, MARGIN)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.fresh:
            return self.fs.sample(rng, n)
        pool = self.pool
        idx = rng.choice(len(pool), size=min(int(n), len(pool)), replace=False)
        return pool[np.sort(idx)]

    def exact(self, X) -> np.ndarray:
        """Feasibility of the rows of X by the map from the start posture (the equilibrium the
        movement ends in), the authoritative check of a proposal (``optim.Constraints``'
        ``exact``): ``fun``'s local solves are fast but, where u is multistable, can land on
        another equilibrium; proposed unchecked, 6-16 % of the episodes of a beta = 1 run ended
        up to 0.25 m from the bar (docs/optim.md). Answers are kept (a pure function of u)."""
        X = np.clip(np.atleast_2d(np.asarray(X, dtype=float)), 0.0, 1.0)
        keys = [x.tobytes() for x in X]
        todo = [i for i, k in enumerate(keys) if k not in self._exact]
        if todo:
            g, _ = self.fs._constraint_from(rest_postures(self.fs.model, X[todo]))
            for j, i in enumerate(todo):
                self._exact[keys[i]] = bool(np.all(g[j] <= 0.0))
        out = np.array([self._exact[k] for k in keys])
        if len(self._exact) > EXACT_MEMO:  # bounded: the oldest answers go first
            for k in list(self._exact)[: len(self._exact) - EXACT_MEMO]:
                del self._exact[k]
        return out

    def verify(self, u):
        """(feasible, rest posture) of u by the continuation map."""
        R = rest_postures(self.fs.model, np.clip(np.asarray(u, dtype=float), 0.0, 1.0)[None])
        g, _ = self.fs._constraint_from(R)
        return bool(np.all(g <= 0.0)), R[0]


def _unreachable_message(fs: FeasibleSet, reach: bool = False) -> str:
    if fs.kind == "bar":
        msg = (f"no stimulation in [0, 1]^{fs.n} brings the hand to rest on the bar at "
               f"x = {fs.target[0]:.4f} m (within {fs.tol:g} m)")
    else:
        msg = (f"no stimulation in [0, 1]^{fs.n} brings the hand to rest at "
               f"({fs.target[0]:.4f}, {fs.target[1]:.4f}) m (within {fs.tol:g} m)")
    if reach:  # where the hand can rest, from a spread of stimulations
        R = rest_postures(fs.model, np.random.default_rng(0).uniform(size=(256, fs.n)))
        h = R.hand[R.ok]
        msg += (f"; the hand comes to rest at x in [{h[:, 0].min():.3f}, {h[:, 0].max():.3f}] m, "
                f"z in [{h[:, 1].min():.3f}, {h[:, 1].max():.3f}] m for 256 random "
                "stimulations (python -m arm26.inspect shows the reachable heights on the bar)")
    return msg
