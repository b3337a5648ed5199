"""Upper-confidence-bound acquisition and its batched maximiser (PAPER.md, optimiser section).

We *minimise* the objective J, so the acquisition to maximise is

    a(u) = beta * sigma(u) - mu(u),

with mu and sigma the GP posterior mean and (latent) standard deviation.  It is evaluated in the
GP's standardised output units; the standardisation is an increasing affine map, so the argmax is
the same as in the original units, and the tolerances do not depend on the scale of J.

:func:`maximize_box` maximises such a vectorised function from many starting points at once (the
restarts).  The restarts are independent, so all of them advance together: each round is one
batched evaluation (matrix products over all points), not a Python loop over restarts.  See
docs/optim.md ("Acquisition maximisation") for why this per-start quasi-Newton method replaces a
single L-BFGS-B on the concatenated vector.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from optim.gp import GaussianProcess

__all__ = [
    "ucb",
    "maximize_box",
    "BoxMaxResult",
    "maximize_constrained",
    "ConstrainedMaxResult",
]

# sigma is floored at sqrt(1e-12 alpha): below that the variance is round-off, and treating sigma as
# constant there keeps its gradient (d var / 2 sigma) finite
_VAR_FLOOR_REL = 1e-12


def ucb(
    gp: GaussianProcess,
    X: np.ndarray,
    beta: float = 0.01,
    order: int = 0,
    exact_hessian: bool = True,
) -> np.ndarray | tuple[np.ndarray, ...]:
    """UCB ``a = beta * sigma - mu`` (standardised units) at the rows of X (m, d), vectorised.

    ``order`` 0 returns ``a`` (m,); 1 returns ``(a, da)`` with ``da`` (m, d) the analytic
    gradient; 2 returns ``(a, da, d2a)`` with ``d2a`` (m, d, d) the Hessian
    (``exact_hessian=False``: the cheap approximation of :meth:`GaussianProcess.posterior`, which
    the optimiser uses in its curvature model).
    """
    if not (np.isfinite(beta) and beta >= 0.0):
        raise ValueError(f"beta must be a finite number >= 0, got {beta!r}")
    post = gp.posterior(X, order=order, exact_hessian=exact_hessian)
    floor = _VAR_FLOOR_REL * gp.alpha_
    live = post.var > floor
    sigma = np.sqrt(np.where(live, post.var, floor))
    a = beta * sigma - post.mu
    if order == 0:
        return a
    # d sigma = d var / (2 sigma); zero where sigma sits on its floor
    w = np.where(live, 0.5 / sigma, 0.0)
    dsigma = w[:, None] * post.dvar
    da = beta * dsigma - post.dmu
    if order == 1:
        return a, da
    # d2 sigma = d2 var / (2 sigma) - d var d var^T / (4 sigma^3)
    w3 = np.where(live, 0.25 / sigma**3, 0.0)
    d2sigma = w[:, None, None] * post.d2var - w3[:, None, None] * (
        post.dvar[:, :, None] * post.dvar[:, None, :]
    )
    return a, da, beta * d2sigma - post.d2mu


class BoxMaxResult(NamedTuple):
    """Outcome of :func:`maximize_box`: final points and values of every start."""

    x: np.ndarray  # (k, d) final point of each start
    value: np.ndarray  # (k,) function value there
    n_iter: np.ndarray  # (k,) Newton iterations each start took
    n_evals: int  # batched function evaluations (each over all still-active starts)
    converged: np.ndarray  # (k,) True where the projected gradient met gtol


def _directions(
    m: np.ndarray, g: np.ndarray, free: np.ndarray, max_step: float
) -> tuple[np.ndarray, np.ndarray]:
    """Modified-Newton descent directions on the free coordinates, batched over starts.

    ``m`` (k, d, d) is each start's curvature model.  Held coordinates get a zero step (their rows
    and columns are replaced by the identity).  The eigenvalues of the restricted model are
    replaced by their absolute values, floored at 1e-6 of the largest, so the direction descends
    even where the model is indefinite (flipping negative curvature keeps a start on a concave
    slope moving at the speed its curvature suggests).  The step is capped at ``max_step`` in the
    infinity norm: the acquisition is multimodal, so the quadratic model is only trusted
    locally.  Also returns the Newton decrement g^T B^{-1} g of the uncapped step: half of it is
    the gain the quadratic model predicts.
    """
    k, d = g.shape
    mask = free[:, :, None] & free[:, None, :]
    mr = np.where(mask, 0.5 * (m + np.swapaxes(m, 1, 2)), 0.0)
    idx = np.arange(d)
    mr[:, idx, idx] = np.where(free, mr[:, idx, idx], 1.0)
    lam, vec = np.linalg.eigh(mr)
    lam = np.abs(lam)
    lam = np.maximum(lam, 1e-6 * lam.max(axis=1, keepdims=True) + 1e-12)
    gf = np.where(free, g, 0.0)
    coef = np.einsum("kji,kj->ki", vec, gf) / lam
    p = -np.einsum("kij,kj->ki", vec, coef)
    p = np.where(free, p, 0.0)
    decrement = -np.einsum("ij,ij->i", gf, p)
    size = np.abs(p).max(axis=1)
    shrink = np.minimum(1.0, max_step / np.maximum(size, 1e-300))
    return p * shrink[:, None], decrement


def _secant_correction(
    corr: np.ndarray, h_new: np.ndarray, s: np.ndarray, y: np.ndarray
) -> np.ndarray:
    """Powell-symmetric-Broyden update of the correction C so that (H_new + C) s = y, batched.

    Structured quasi-Newton (Dennis & Walker 1981; Nocedal & Wright sec. 10.3): the analytic
    Hessian H covers what is cheap to compute, the secant-updated C what is not (here the
    variance term dropped by ``exact_hessian=False``).  Rows with s = 0 keep their C.
    """
    r = y - np.einsum("kij,kj->ki", h_new + corr, s)
    ss = np.einsum("ki,ki->k", s, s)
    ok = ss > 1e-300
    ss = np.where(ok, ss, 1.0)[:, None, None]
    rs = np.einsum("ki,ki->k", r, s)[:, None, None]
    upd = (r[:, :, None] * s[:, None, :] + s[:, :, None] * r[:, None, :]) / ss
    upd -= rs * (s[:, :, None] * s[:, None, :]) / ss**2
    return corr + np.where(ok[:, None, None], upd, 0.0)


def maximize_box(
    fun: Callable[[np.ndarray, int], tuple[np.ndarray, ...]],
    starts: np.ndarray,
    maxiter: int = 12,
    gtol: float = 1e-6,
    ftol: float = 1e-7,
    max_step: float = 0.3,
    backtracks: int = 2,
    merge_tol: float = 0.05,
    prune: bool = True,
) -> BoxMaxResult:
    """Maximise a vectorised function on [0, 1]^d from every row of ``starts`` at once.

    ``fun(X, 2)`` must return ``(value, grad, hess)`` for the rows of X (shapes (k,), (k, d),
    (k, d, d)).  The gradient must be exact; ``hess`` may be an approximation.

    Method - a projected structured quasi-Newton method, vectorised over the starts.  Each start
    keeps its own curvature model H + C: H the Hessian ``fun`` returns at the current point, C a
    secant correction (:func:`_secant_correction`) for what H misses.  Per-start models do not
    pollute each other's curvature as one L-BFGS-B on the concatenated vector would.
    Coordinates on a bound whose gradient points outwards are held; on the others a modified
    Newton step (:func:`_directions`) is projected onto the box.  If it fails the Armijo
    condition, the start tries the shorter steps 0.25^j (j = 1 .. ``backtracks``) together in the
    next round and keeps the longest that passes.  Each round is one batched call of ``fun``
    serving every active start, whatever stage it is at.

    A start has converged when its projected gradient is below ``gtol`` or the gain its quadratic
    model predicts (half the Newton decrement) is below ``ftol`` relative to max(1, |value|).  It
    also stops when an accepted step gained less than that, no backtracked step passes, after
    ``maxiter`` accepted steps, when it comes within ``merge_tol`` (max norm) of a start with a
    better value (:func:`_covered`), or (``prune``) when it is converging (its decrement at least
    halved over the last step) and ten times its predicted gain would still leave it below the
    best start; stopped starts leave the batch, so later rounds are cheaper.
    Every accepted step increases the value, so each result is at least as good as its start.
    """
    x = np.clip(np.array(starts, dtype=float), 0.0, 1.0)
    k, d = x.shape
    f, g, model = (-np.asarray(v, dtype=float) for v in fun(x, 2))  # minimise -fun
    corr = np.zeros_like(model)
    p = np.zeros_like(x)
    back = np.zeros(k, dtype=bool)  # True: the full step failed, try the shorter ones
    last_decrement = np.full(k, np.inf)
    n_evals = 1
    n_iter = np.zeros(k, dtype=int)
    converged = _projected_gradient_small(x, g, gtol)
    running = ~converged
    shorter = 0.25 ** np.arange(1, backtracks + 1)
    while running.any():
        fresh = np.flatnonzero(running & ~back)
        xf, gf = x[fresh], g[fresh]
        held = ((xf <= 0.0) & (gf > 0.0)) | ((xf >= 1.0) & (gf < 0.0))
        p[fresh], decrement = _directions(model[fresh], gf, ~held, max_step)
        # converged when the model promises less than ftol (relative): a scale-free test, where
        # a gradient test would demand 1e-8 precision in x at curvatures ~100
        done = fresh[0.5 * decrement <= ftol * np.maximum(1.0, np.abs(f[fresh]))]
        converged[done] = True
        running[done] = False
        # dominated: converging (decrement at least halved since the last step) and even ten
        # times the gain the model promises would leave it below the best start
        previous = last_decrement[fresh]
        hopeless = (
            prune
            & np.isfinite(previous)
            & (decrement <= 0.5 * previous)
            & (f[fresh] - 5.0 * decrement > f.min())
        )
        running[fresh[hopeless]] = False
        last_decrement[fresh] = decrement
        active = np.flatnonzero(running)
        if active.size == 0:
            break
        # trial steps: the full one for fresh starts, all shorter ones for backtracking starts
        counts = np.where(back[active], backtracks, 1)
        owner = np.repeat(active, counts)
        first_row = np.cumsum(counts) - counts  # where each start's trials begin
        t = np.ones(owner.size)
        for j in range(1, backtracks + 1):
            rows = first_row[back[active]] + (j - 1)
            t[rows] = shorter[j - 1]
        cand = np.clip(x[owner] + t[:, None] * p[owner], 0.0, 1.0)
        val, grad, hess = (-np.asarray(v, dtype=float) for v in fun(cand, 2))
        n_evals += 1
        decrease = np.einsum("ij,ij->i", g[owner], cand - x[owner])
        armijo = (decrease < 0.0) & (val <= f[owner] + 1e-4 * decrease)
        # per start, the first passing trial is the longest passing step (trials run long->short)
        pos = np.flatnonzero(armijo)
        take = np.full(k, -1)
        take[owner[pos[::-1]]] = pos[::-1]  # reversed, so the first passing trial wins
        chosen = take[active]
        moved, j = active[chosen >= 0], chosen[chosen >= 0]
        failed = active[chosen < 0]
        stalled = failed[back[failed]]
        back[failed] = True
        gain = f[moved] - val[j]
        corr[moved] = _secant_correction(
            corr[moved], hess[j], cand[j] - x[moved], grad[j] - g[moved]
        )
        model[moved] = hess[j] + corr[moved]
        x[moved], f[moved], g[moved] = cand[j], val[j], grad[j]
        back[moved] = False
        n_iter[moved] += 1
        conv = moved[_projected_gradient_small(x[moved], g[moved], gtol)]
        converged[conv] = True
        small = moved[gain <= ftol * np.maximum(1.0, np.abs(f[moved]))]
        capped = moved[n_iter[moved] >= maxiter]
        for stop in (stalled, conv, small, capped):
            running[stop] = False
        if merge_tol > 0.0:
            running[_covered(x, f, np.flatnonzero(running), merge_tol)] = False
    return BoxMaxResult(x, -f, n_iter, n_evals, converged)


def _covered(x: np.ndarray, f: np.ndarray, active: np.ndarray, tol: float) -> np.ndarray:
    """Active starts within ``tol`` (max norm) of another start with a lower (better) value.

    Such a start is in the basin another start already covers, so following it further would
    only repeat that start's work (the rule of multi-level single linkage, Rinnooy Kan & Timmer
    1987).  Ties are broken by index, so exactly one of two coinciding starts goes on.
    """
    if active.size == 0:
        return active
    near = np.abs(x[active, None, :] - x[None, :, :]).max(axis=2) <= tol  # (k_active, k)
    idx = np.arange(x.shape[0])
    tie = (f[None, :] == f[active, None]) & (idx[None, :] < active[:, None])
    better = (f[None, :] < f[active, None]) | tie
    return active[(near & better).any(axis=1)]


def _projected_gradient_small(x: np.ndarray, g: np.ndarray, gtol: float) -> np.ndarray:
    """Per row: is the projected gradient (of the minimisation) below gtol in the max norm?"""
    return np.abs(np.clip(x - g, 0.0, 1.0) - x).max(axis=1) <= gtol


# ---------------------------------------------------------------------- known constraints
class ConstrainedMaxResult(NamedTuple):
    """Outcome of :func:`maximize_constrained`."""

    x: np.ndarray  # (d,) the chosen feasible point
    value: float  # acquisition value there
    source: str  # "polished" (an SLSQP end point), "restored" (pulled back into the set), "start"
    n_polished: int  # starts polished by SLSQP
    n_rounds: int  # lockstep rounds (each one batched acquisition and constraint call)
    n_evals: int  # points evaluated by the acquisition during the polish
    n_infeasible_ends: int  # SLSQP end points that violated g <= 0 (restored or dropped)


_KERNEL: list = []  # [kernel or None], decided on first use


def _slsqp_kernel() -> Callable | None:
    """scipy's reverse-communication SLSQP step (scipy >= 1.16), or None if unavailable.

    It is a private scipy routine, so on first use it is tried on a small problem with a known
    answer (min (x0 - 0.3)^2 + (x1 - 0.6)^2 subject to x0 + x1 <= 0.5 in the unit square:
    (0.1, 0.4)); if it is missing, its signature changed or the answer is wrong, the public
    sequential path is used and a RuntimeWarning says so.
    """
    if not _KERNEL:
        kernel = None
        try:
            from scipy.optimize._slsqplib import slsqp as kernel

            target = np.array([0.3, 0.6])

            def f(U: np.ndarray, order: int) -> tuple[np.ndarray, ...]:
                r = U - target
                val, grad = -(r**2).sum(axis=1), -2.0 * r
                return (val,) if order == 0 else (val, grad)

            def c(U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                return (U.sum(axis=1) - 0.5)[:, None], np.ones((U.shape[0], 1, 2))

            x = _slsqp_lockstep(kernel, f, c, np.array([[0.9, 0.9], [0.0, 0.1]]), 50, 1e-12)[0]
            if not np.allclose(x, [[0.1, 0.4], [0.1, 0.4]], atol=1e-6):
                raise ValueError(f"probe ended at {x.tolist()}")
        except Exception as exc:  # any failure means: do not use it
            import warnings

            warnings.warn(
                f"optim: scipy's SLSQP kernel is unusable here ({type(exc).__name__}: {exc}); "
                "constrained asks run their SLSQP solves one after another (slower)",
                RuntimeWarning,
                stacklevel=3,
            )
            kernel = None
        _KERNEL.append(kernel)
    return _KERNEL[0]


def _finite_constraints(g: np.ndarray, dg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """g, dg with NaN rows replaced by a clear violation (SLSQP cannot digest NaN)."""
    bad = ~np.isfinite(g)
    if not bad.any() and np.all(np.isfinite(dg)):
        return g, dg
    finite = g[~bad]
    big = 10.0 * max(1.0, float(np.abs(finite).max()) if finite.size else 1.0)
    g = np.where(bad, big, g)
    dg = np.where(np.isfinite(dg) & ~bad[:, :, None], dg, 0.0)
    return g, dg


def maximize_constrained(
    fun: Callable[[np.ndarray, int], tuple[np.ndarray, ...]],
    con: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    starts: np.ndarray,
    polish: int = 4,
    maxiter: int = 40,
    ftol: float = 1e-9,
    restore_steps: int = 30,
    margin: float = 1e-8,
    admissible: Callable[[np.ndarray], np.ndarray] | None = None,
) -> ConstrainedMaxResult | None:
    """Maximise ``fun`` over [0, 1]^d subject to ``con(u) <= 0`` from feasible ``starts``.

    ``fun(U, order)`` is vectorised like the UCB (order 0: values (m,); 1: values and gradients
    (m, d); 2: also Hessians (m, d, d), used once for scaling); ``con(U)`` returns g (m, k) and
    the Jacobians (m, k, d).  Every start must be feasible (the caller's sampler guarantees it).
    Method:

    1. the acquisition at all starts, one batched call;
    2. the ``polish`` best starts are polished by SLSQP (scipy's, analytic gradients and
       constraint Jacobians, box bounds), all of them in lockstep: each round is one batched
       acquisition call and one batched constraint call for every start that needs a new point.
       SLSQP sees the objective divided by its typical curvature at those starts and each
       constraint divided by the median norm of its gradient there (scale-free tolerances);
    3. an end point with some g > 0 (SLSQP meets constraints only to its tolerance, and is
       given them tightened by ``margin``, a distance in u) is restored (:func:`_restore`):
       Gauss-Newton steps onto the violated constraints, else bisection on the segment from its
       (feasible) start, ``restore_steps`` halvings, keeping the feasible side;
    4. the result is the best, by acquisition value, of the feasible end points and *all*
       starts, so it is always feasible and never worse than the best start.

    ``admissible(U)`` (optional) masks the points that may be returned: starts it rejects are
    dropped before anything else, end points it rejects are not chosen (the optimiser uses it
    to keep proposals away from points already evaluated).  None is returned when no start is
    admissible.
    """
    starts = np.array(starts, dtype=float)
    if admissible is not None:
        starts = starts[np.asarray(admissible(starts), dtype=bool)]
        if starts.shape[0] == 0:
            return None
    k, d = starts.shape
    values = np.asarray(fun(starts, 0), dtype=float)
    order = np.argsort(-values, kind="stable")[: max(0, min(polish, k))]
    best_i = int(np.argmax(values))
    best = (float(values[best_i]), starts[best_i].copy(), "start")
    if order.size == 0:
        return ConstrainedMaxResult(best[1], best[0], "start", 0, 0, 0, 0)
    # SLSQP's quasi-Newton model starts from the identity: scale the objective so that its
    # curvature at the polished starts is about 1, else the first steps are far too long/short
    hess = np.asarray(fun(starts[order], 2)[2], dtype=float)
    scale = float(np.median(np.abs(np.linalg.eigvalsh(0.5 * (hess + hess.transpose(0, 2, 1))))
                            .max(axis=1)))
    scale = scale if np.isfinite(scale) and scale > 0.0 else 1.0

    def scaled(U: np.ndarray, o: int) -> tuple[np.ndarray, ...]:
        return tuple(np.asarray(v, dtype=float) / scale for v in fun(U, o))

    # each constraint in units of distance (in u): divided by the median norm of its gradient at
    # the polished starts, so SLSQP's absolute tolerances mean the same whatever units g has
    dg0 = _finite_constraints(*con(starts[order]))[1]
    cscale = np.median(np.linalg.norm(dg0, axis=2), axis=0)
    cscale = np.where(np.isfinite(cscale) & (cscale > 0.0), cscale, 1.0)

    def con_scaled(U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # tightened by `margin` (a distance in u): SLSQP meets an active constraint only to its
        # tolerance, and a point a hair outside is not feasible
        g, dg = _finite_constraints(*con(U))
        return g / cscale + margin, dg / cscale[:, None]

    kernel = _slsqp_kernel()
    if kernel is not None:
        ends, rounds, n_evals = _slsqp_lockstep(
            kernel, scaled, con_scaled, starts[order], maxiter, ftol
        )
    else:  # scipy without the kernel (tested by disabling it)
        ends, rounds, n_evals = _slsqp_sequential(
            scaled, con_scaled, starts[order], maxiter, ftol
        )
    end_vals = np.asarray(fun(ends, 0), dtype=float)
    g = con(ends)[0]
    ok = np.all(g <= 0.0, axis=1)
    n_bad = int((~ok).sum())
    source = np.array(["polished"] * ends.shape[0], dtype=object)
    if n_bad and restore_steps > 0:
        bad = np.flatnonzero(~ok)
        pulled = _restore(con, starts[order][bad], ends[bad], restore_steps)
        ends[bad] = pulled
        end_vals[bad] = np.asarray(fun(pulled, 0), dtype=float)
        ok[bad] = True  # the bisection keeps the feasible side of every segment
        source[bad] = "restored"
    if admissible is not None:
        ok &= np.asarray(admissible(ends), dtype=bool)
    for i in np.flatnonzero(ok):
        if end_vals[i] > best[0]:
            best = (float(end_vals[i]), ends[i].copy(), str(source[i]))
    return ConstrainedMaxResult(best[1], best[0], best[2], int(order.size), rounds, n_evals, n_bad)


def _restore(con: Callable, inside: np.ndarray, outside: np.ndarray, steps: int) -> np.ndarray:
    """Feasible points next to the infeasible ``outside`` rows (``inside``: their feasible starts).

    First up to three Gauss-Newton steps on the violated constraints, each aiming a distance
    1e-9, 1e-7, 1e-5 (in u) inside, kept where they end feasible (SLSQP's ends are typically out
    by ~1e-12, so one step suffices and moves ~1e-9); the rows still infeasible get the bisection
    of :func:`_pull_back` towards their start.
    """
    x = outside.copy()
    todo = np.arange(x.shape[0])
    for depth in (1e-9, 1e-7, 1e-5):
        g, dg = _finite_constraints(*con(x[todo]))
        viol = g > 0.0
        norm2 = np.einsum("mkd,mkd->mk", dg, dg)
        norm = np.sqrt(norm2)
        # the violated constraints' Newton corrections, summed (few constraints are active)
        step = np.where(viol & (norm2 > 0.0), (g + depth * norm) / np.where(norm2 > 0, norm2, 1.0),
                        0.0)
        trial = np.clip(x[todo] - np.einsum("mk,mkd->md", step, dg), 0.0, 1.0)
        ok = np.all(con(trial)[0] <= 0.0, axis=1)
        x[todo[ok]] = trial[ok]
        todo = todo[~ok]
        if todo.size == 0:
            return x
    x[todo] = _pull_back(con, inside[todo], outside[todo], steps)
    return x


def _pull_back(con: Callable, inside: np.ndarray, outside: np.ndarray, steps: int) -> np.ndarray:
    """Bisection on the segments inside -> outside: the feasible point nearest ``outside`` found.

    ``inside`` rows are feasible, ``outside`` rows are not; the invariant keeps t_lo feasible, so
    the result is feasible (t = 0 is the start itself).  Batched: one constraint call a halving.
    """
    lo = np.zeros(inside.shape[0])
    hi = np.ones(inside.shape[0])
    step = outside - inside
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        ok = np.all(con(inside + mid[:, None] * step)[0] <= 0.0, axis=1)
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    return np.clip(inside + lo[:, None] * step, 0.0, 1.0)


def _slsqp_lockstep(
    kernel: Callable,
    fun: Callable,
    con: Callable,
    x0: np.ndarray,
    maxiter: int,
    ftol: float,
) -> tuple[np.ndarray, int, int]:
    """SLSQP from every row of x0, advanced together by scipy's reverse-communication kernel.

    Each instance follows exactly the protocol of ``scipy.optimize.minimize(method="SLSQP")``:
    objective and constraint values are handed over when the kernel asks for them (mode 1),
    gradients and Jacobians when it asks for those (mode -1).  Values and gradients are computed
    together (order 1), so a gradient request at the last evaluated point costs nothing.
    Minimises -fun subject to -g >= 0 and the unit box.
    """
    p, n = x0.shape
    xs = np.clip(x0.copy(), 0.0, 1.0)
    a, da = fun(xs, 1)
    g, dg = _finite_constraints(*con(xs))
    m = g.shape[1]
    n_evals = p
    xl, xu = np.zeros(n), np.ones(n)
    size = n * (n + 1) // 2 + 3 * m * n + 9 * m + 8 * n * n + 35 * n + 28
    runs = []
    for i in range(p):
        state = {
            "acc": float(ftol), "alpha": 0.0, "f0": 0.0, "gs": 0.0, "h1": 0.0, "h2": 0.0,
            "h3": 0.0, "h4": 0.0, "t": 0.0, "t0": 0.0, "tol": 10.0 * ftol, "exact": 0,
            "inconsistent": 0, "reset": 0, "iter": 0, "itermax": int(maxiter), "line": 0,
            "m": m, "meq": 0, "mode": 0, "n": n,
        }
        runs.append({
            "state": state,
            "x": xs[i].copy(),
            "f": float(-a[i]),
            "grad": -da[i].copy(),
            "C": np.asfortranarray(-dg[i]),
            "d": -g[i].copy(),
            "mult": np.zeros(m + 2 * n + 2),
            "buffer": np.zeros(size),
            "indices": np.zeros(m + 2 * n + 2, dtype=np.int32),
            # the last evaluated point and its gradient / Jacobian (for the mode -1 requests)
            "cache": (xs[i].copy(), -da[i].copy(), np.asfortranarray(-dg[i])),
        })
    active = list(range(p))
    rounds = 0
    while active:
        need = []
        for i in active:
            r = runs[i]
            while True:  # until this instance needs a new evaluation or has finished
                kernel(r["state"], r["f"], r["grad"], r["C"], r["d"], r["x"], r["mult"], xl, xu,
                       r["buffer"], r["indices"])
                mode = r["state"]["mode"]
                if mode == -1:
                    cx, cg, cC = r["cache"]
                    if np.array_equal(cx, np.clip(r["x"], 0.0, 1.0)):
                        # the gradient at the point just evaluated: computed with its value
                        r["grad"], r["C"] = cg.copy(), np.array(cC, order="F")
                        continue
                if abs(mode) == 1:
                    need.append(i)
                break
        active = need
        if need:
            rounds += 1
            U = np.clip(np.array([runs[i]["x"] for i in need]), 0.0, 1.0)
            a, da = fun(U, 1)
            g, dg = _finite_constraints(*con(U))
            n_evals += len(need)
            for j, i in enumerate(need):
                r = runs[i]
                r["cache"] = (U[j].copy(), -da[j].copy(), np.asfortranarray(-dg[j]))
                if r["state"]["mode"] == 1:
                    r["f"], r["d"] = float(-a[j]), -g[j].copy()
                else:
                    r["grad"], r["C"] = -da[j].copy(), np.asfortranarray(-dg[j])
    return np.clip(np.array([r["x"] for r in runs]), 0.0, 1.0), rounds, n_evals


def _slsqp_sequential(
    fun: Callable, con: Callable, x0: np.ndarray, maxiter: int, ftol: float
) -> tuple[np.ndarray, int, int]:
    """The same solves one after another through the public ``scipy.optimize.minimize``."""
    from scipy.optimize import minimize

    ends = np.empty_like(x0)
    n_evals = 0
    for i, x in enumerate(x0):
        def obj(u: np.ndarray) -> tuple[float, np.ndarray]:
            a, da = fun(u[None, :], 1)
            return float(-a[0]), -da[0]

        cons = {
            "type": "ineq",
            "fun": lambda u: -_finite_constraints(*con(u[None, :]))[0][0],
            "jac": lambda u: -_finite_constraints(*con(u[None, :]))[1][0],
        }
        res = minimize(obj, x, jac=True, method="SLSQP", bounds=[(0.0, 1.0)] * x0.shape[1],
                       constraints=[cons], options={"maxiter": maxiter, "ftol": ftol})
        ends[i] = np.clip(res.x, 0.0, 1.0)
        n_evals += int(res.nfev)
    return ends, 0, n_evals
