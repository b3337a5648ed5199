"""optim known constraints: Constraints, band / band_sampler, constrained BO and random search.

Benchmark: Hartmann-6 on the curved band |h(x)| <= 0.05 around the 5-D manifold
h(x) = x6 - 0.25 - 0.5 ||x[:5] - 0.5||^2 = 0 (the unconstrained minimum, -3.32 at x6 = 0.66, lies
off the band, h = +0.26 there).  The band's minimum, F_BAND at X_BAND (optim.test_functions), was
found once by scipy SLSQP (ftol 1e-14) from the 300 best of 20000 band samples (band_sampler,
rng seed 12345); ``test_band_optimum_recomputed`` (slow) repeats that search.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from optim import BayesianOptimizer, Constraints, RandomSearch
from optim.acquisition import maximize_constrained
from optim.constraints import band, band_sampler
from optim.test_functions import (
    HARTMANN6_BAND_ARGMIN,
    HARTMANN6_BAND_MIN,
    HARTMANN6_BAND_TOL,
    hartmann6,
    hartmann6_band_h,
)

UNIT6 = [[0.0, 1.0]] * 6
TOL = HARTMANN6_BAND_TOL
F_BAND = HARTMANN6_BAND_MIN
X_BAND = HARTMANN6_BAND_ARGMIN
h_curved = hartmann6_band_h


@pytest.fixture(autouse=True)
def _one_blas_thread():
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        yield


def band6(name: str = "band") -> Constraints:
    return band(h_curved, UNIT6, TOL, name=name)


def _run(opt, n: int, f=hartmann6) -> np.ndarray:
    asked = []
    for _ in range(n):
        x = opt.ask()
        asked.append(x)
        opt.tell(x, f(x))
    return np.array(asked)


# ---------------------------------------------------------------- the benchmark itself
def test_band_optimum_is_feasible_and_below_dense_sampling():
    c = band6()
    x = X_BAND[None, :]
    # stored to 8 digits: feasible to 1e-8 (the optimum lies on the band's edge, h = +tol)
    assert c.values(x)[0, 0] <= 1e-8
    assert abs(abs(h_curved(x)[0][0]) - TOL) < 1e-7
    assert hartmann6(X_BAND) == pytest.approx(F_BAND, abs=1e-7)
    S = c.sample(np.random.default_rng(7), 5000)
    assert S.shape == (5000, 6) and c.feasible(S).all()
    assert hartmann6(S).min() > F_BAND + 0.1  # measured: 0.185 above; no sample beats it
    assert F_BAND > -3.32237 + 0.5  # and the constraint is active


@pytest.mark.slow
def test_band_optimum_recomputed():
    from scipy.optimize import minimize

    c = band6()
    S = c.sample(np.random.default_rng(12345), 20000)
    cons = {
        "type": "ineq",
        "fun": lambda x: -c.values(x[None])[0],
        "jac": lambda x: -c.evaluate(x[None])[1][0],
    }
    best = np.inf
    for x0 in S[np.argsort(hartmann6(S))[:300]]:
        r = minimize(hartmann6, x0, method="SLSQP", bounds=UNIT6, constraints=[cons],
                     options={"ftol": 1e-14, "maxiter": 500})
        if c.values(r.x[None])[0, 0] <= 1e-9:
            best = min(best, r.fun)
    assert best == pytest.approx(F_BAND, abs=1e-6)


# ---------------------------------------------------------------- feasibility of every ask
def test_every_bo_ask_is_feasible_initial_design_and_batches():
    c = band6()
    bo = BayesianOptimizer(UNIT6, seed=1, n_init=6, constraints=c)
    design = bo.ask_batch(6)  # the initial design, one sampler call
    assert design.shape == (6, 6) and c.feasible(design).all()
    bo.tell(design, hartmann6(design))
    asked = _run(bo, 12)
    assert c.feasible(asked).all()
    assert bo.last_ask_info["acquisition"]["source"] in ("polished", "restored", "start")
    for lie in ("max", "believer"):
        batch = bo.ask_batch(3, lie=lie)
        assert c.feasible(batch).all()
    # every asked point inside the box as well
    assert np.all((asked >= 0.0) & (asked <= 1.0))


def test_every_random_search_ask_is_feasible():
    c = band6()
    rs = RandomSearch(UNIT6, seed=2, constraints=c)
    single = np.array([rs.ask() for _ in range(20)])
    batch = rs.ask_batch(50)
    assert batch.shape == (50, 6)
    assert c.feasible(single).all() and c.feasible(batch).all()
    # the points cover the band: both of its sides and a wide range of the manifold
    hv = h_curved(batch)[0]
    assert hv.min() < -0.5 * TOL and hv.max() > 0.5 * TOL
    assert np.ptp(batch[:, 0]) > 0.8


def test_bo_never_asks_where_the_constraint_cannot_be_evaluated():
    base = band6()

    def fun(X):
        g, dg = base.fun(X)
        g = np.where(X[:, :1] > 0.5, np.nan, g)  # x1 > 0.5: "cannot evaluate"
        return g, dg

    def sample(rng, n):
        X = base.sample(rng, 3 * n)
        return X[X[:, 0] <= 0.5][:n]

    c = Constraints(fun, sample, name="half")
    assert not c.feasible(np.full((1, 6), 0.7))[0]
    assert c.violation(np.full((1, 6), 0.7))[0] == np.inf
    bo = BayesianOptimizer(UNIT6, seed=0, n_init=5, constraints=c)
    asked = _run(bo, 15)
    assert np.all(asked[:, 0] <= 0.5) and c.feasible(asked).all()


# ---------------------------------------------------------------- optimisation quality
def test_bo_beats_random_search_on_the_band():
    """40 evaluations (10 initial + 30 BO), seeds 0-3, the same feasible set and sampler.

    Measured gaps to F_BAND: BO 0.13, 1.09, 0.006, 1.09 (two seeds stop in a local minimum with
    the paper's beta = 0.01), random search 1.95, 1.52, 0.99, 1.71.
    """
    gaps_bo, gaps_rs = [], []
    for seed in range(4):
        bo = BayesianOptimizer(UNIT6, seed=seed, constraints=band6())
        rs = RandomSearch(UNIT6, seed=seed, constraints=band6())
        _run(bo, 40)
        _run(rs, 40)
        assert bo.best_y >= F_BAND - 1e-9 and rs.best_y >= F_BAND - 1e-9
        gaps_bo.append(bo.best_y - F_BAND)
        gaps_rs.append(rs.best_y - F_BAND)
    gaps_bo, gaps_rs = np.array(gaps_bo), np.array(gaps_rs)
    assert np.all(gaps_bo < gaps_rs - 0.2)
    assert gaps_bo.mean() < 0.6 * gaps_rs.mean()
    assert np.sum(gaps_bo < 0.2) >= 2


@pytest.mark.slow
def test_bo_finds_the_band_optimum_in_half_the_runs():
    """60 evaluations, seeds 0-5: BO better than random search by > 0.2 in every run and within
    0.02 of F_BAND in at least 3 (measured BO 0.132, 1.088, 0.003, 1.088, 0.003, 0.011 - seeds
    1 and 3 stay in a local minimum with beta = 0.01, also at 100 evaluations - against random
    search 1.95, 1.45, 0.99, 1.61, 1.68, 1.43)."""
    gaps, gaps_rs = [], []
    for seed in range(6):
        bo = BayesianOptimizer(UNIT6, seed=seed, constraints=band6())
        rs = RandomSearch(UNIT6, seed=seed, constraints=band6())
        _run(bo, 60)
        _run(rs, 60)
        gaps.append(bo.best_y - F_BAND)
        gaps_rs.append(rs.best_y - F_BAND)
    gaps, gaps_rs = np.array(gaps), np.array(gaps_rs)
    assert np.all(gaps < gaps_rs - 0.2)
    assert np.sum(gaps < 0.02) >= 3


def test_constrained_acquisition_maximiser_on_a_known_problem():
    """max u0 + u1 subject to u0^2 + u1^2 <= 0.5 (a disc) in the unit square: (0.5, 0.5)."""

    def fun(U, order):
        d = U.shape[1]
        val = U[:, 0] + U[:, 1]
        grad = np.zeros_like(U)
        grad[:, :2] = 1.0
        if order == 0:
            return val
        if order == 1:
            return val, grad
        return val, grad, np.zeros((U.shape[0], d, d))

    def con(U):
        g = (U[:, 0] ** 2 + U[:, 1] ** 2 - 0.5)[:, None]
        dg = np.zeros((U.shape[0], 1, U.shape[1]))
        dg[:, 0, 0], dg[:, 0, 1] = 2 * U[:, 0], 2 * U[:, 1]
        return g, dg

    starts = np.random.default_rng(0).random((10, 3)) * 0.5
    res = maximize_constrained(fun, con, starts, polish=3)
    assert con(res.x[None])[0][0, 0] <= 0.0
    assert res.value == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(res.x[:2], [0.5, 0.5], atol=1e-4)
    assert res.source in ("polished", "restored")


def test_fallback_to_the_best_start_when_no_end_point_is_feasible():
    """A feasible set of isolated points (the starts): every polished end is infeasible, the
    pull-back ends on the start itself, and the best start by acquisition value is returned."""
    starts = np.random.default_rng(1).random((8, 2))

    def fun(U, order):
        val = -((U - 0.9) ** 2).sum(axis=1)
        grad = -2.0 * (U - 0.9)
        if order == 0:
            return val
        if order == 1:
            return val, grad
        return val, grad, np.broadcast_to(-2.0 * np.eye(2), (U.shape[0], 2, 2))

    def con(U):  # feasible only exactly at a start
        d2 = ((U[:, None, :] - starts[None, :, :]) ** 2).sum(axis=2)
        i = np.argmin(d2, axis=1)
        g = d2[np.arange(U.shape[0]), i][:, None]
        dg = (2.0 * (U - starts[i]))[:, None, :]
        return g, dg

    res = maximize_constrained(fun, con, starts, polish=4)
    best = int(np.argmax(fun(starts, 0)))
    np.testing.assert_array_equal(res.x, starts[best])
    assert res.n_infeasible_ends >= 1 and res.source == "start"


# ---------------------------------------------------------------- determinism and resume
def test_same_seed_same_asks_bit_for_bit():
    a = _run(BayesianOptimizer(UNIT6, seed=5, constraints=band6()), 16)
    b = _run(BayesianOptimizer(UNIT6, seed=5, constraints=band6()), 16)
    np.testing.assert_array_equal(a, b)
    c = _run(BayesianOptimizer(UNIT6, seed=6, constraints=band6()), 12)
    assert not np.array_equal(a[:12], c)
    ra = RandomSearch(UNIT6, seed=3, constraints=band6()).ask_batch(20)
    rb = RandomSearch(UNIT6, seed=3, constraints=band6()).ask_batch(20)
    np.testing.assert_array_equal(ra, rb)


@pytest.mark.parametrize("n_before", [4, 14])  # inside the initial design; in the BO phase
def test_state_round_trip_continues_bit_identically(n_before):
    bo = BayesianOptimizer(UNIT6, seed=2, constraints=band6())
    _run(bo, n_before)
    state = json.loads(json.dumps(bo.state()))
    assert state["constraints"] == "band" and state["polish"] == 4
    resumed = BayesianOptimizer.from_state(state, constraints=band6())
    np.testing.assert_array_equal(_run(bo, 5), _run(resumed, 5))
    rs = RandomSearch(UNIT6, seed=2, constraints=band6())
    _run(rs, 3)
    rs2 = RandomSearch.from_state(json.loads(json.dumps(rs.state())), constraints=band6())
    np.testing.assert_array_equal(rs.ask_batch(4), rs2.ask_batch(4))


def test_from_state_refuses_mixing_constrained_and_unconstrained():
    bo = BayesianOptimizer(UNIT6, seed=0, constraints=band6())
    plain = BayesianOptimizer(UNIT6, seed=0)
    with pytest.raises(ValueError, match="made with constraints 'band'"):
        BayesianOptimizer.from_state(bo.state())
    with pytest.raises(ValueError, match="given 'other'"):
        BayesianOptimizer.from_state(bo.state(), constraints=band6("other"))
    with pytest.raises(ValueError, match="made with constraints None"):
        BayesianOptimizer.from_state(plain.state(), constraints=band6())
    with pytest.raises(ValueError, match="made with constraints 'band'"):
        RandomSearch.from_state(RandomSearch(UNIT6, constraints=band6()).state())


def test_unconstrained_behaviour_unchanged():
    """constraints=None is the default optimiser: same asks, same state keys as before."""
    a = _run(BayesianOptimizer(UNIT6, seed=4), 14)
    opt = BayesianOptimizer(UNIT6, seed=4, constraints=None)
    b = _run(opt, 14)
    np.testing.assert_array_equal(a, b)
    assert "constraints" not in opt.state() and "polish" not in opt.state()
    rs = RandomSearch(UNIT6, seed=4, constraints=None)
    np.testing.assert_array_equal(rs.ask_batch(3), RandomSearch(UNIT6, seed=4).ask_batch(3))
    assert "constraints" not in rs.state()


# ---------------------------------------------------------------- band helpers
def test_band_sampler_vector_valued_h_and_determinism():
    """||h|| <= tol for h: R^3 -> R^2 (a curve in the unit cube), Gauss-Newton projection."""

    def h2(X):
        v = np.stack([X[:, 1] - X[:, 0] ** 2, X[:, 2] - 0.5], axis=1)
        J = np.zeros((X.shape[0], 2, 3))
        J[:, 0, 0], J[:, 0, 1], J[:, 1, 2] = -2 * X[:, 0], 1.0, 1.0
        return v, J

    bounds = [[0.0, 1.0]] * 3
    c = band(h2, bounds, 0.02, name="curve")
    X = c.sample(np.random.default_rng(0), 200)
    assert X.shape == (200, 3) and c.feasible(X).all()
    assert np.linalg.norm(h2(X)[0], axis=1).max() <= 0.02
    np.testing.assert_array_equal(X, c.sample(np.random.default_rng(0), 200))
    s = band_sampler(h2, bounds, 0.02)
    np.testing.assert_array_equal(s(np.random.default_rng(0), 200), X)
    # g is differentiable: its Jacobian matches finite differences
    x = X[:5]
    g, dg = c.evaluate(x)
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1e-6
        fd = (c.values(x + e) - c.values(x - e)) / 2e-6
        np.testing.assert_allclose(fd, dg[:, :, j], rtol=1e-5, atol=1e-8)


def test_band_sampler_may_return_fewer_points():
    # an impossible band (h = 2 has no solution in the box): nothing is found, the BO says so
    s = band_sampler(lambda X: (X[:, 0] - 2.0, np.tile([1.0, 0.0], (len(X), 1))),
                     [[0.0, 1.0]] * 2, 0.1, rounds=2)
    assert s(np.random.default_rng(0), 5).shape == (0, 2)
    c = band(lambda X: (X[:, 0] - 2.0, np.tile([1.0, 0.0], (len(X), 1))),
             [[0.0, 1.0]] * 2, 0.1, rounds=2)
    with pytest.raises(ValueError, match="found only 0 of 1 feasible points"):
        RandomSearch([[0.0, 1.0]] * 2, constraints=c).ask()
    with pytest.raises(ValueError, match="found only 0 of 10"):
        BayesianOptimizer([[0.0, 1.0]] * 2, constraints=c).ask_batch(10)


# ---------------------------------------------------------------- validation
def _good_fun(X):
    return band6().fun(X)


def _good_sample(rng, n):
    return band6().sample(rng, n)


def test_constraints_refuse_non_callables():
    with pytest.raises(ValueError, match="fun must be callable"):
        Constraints(np.zeros(3), _good_sample)
    with pytest.raises(ValueError, match="sample must be callable"):
        Constraints(_good_fun, "uniform")
    with pytest.raises(ValueError, match="name must be a non-empty string"):
        Constraints(_good_fun, _good_sample, name="")
    with pytest.raises(ValueError, match="optim.Constraints"):
        BayesianOptimizer(UNIT6, constraints=(_good_fun, _good_sample))
    with pytest.raises(ValueError, match="optim.Constraints"):
        RandomSearch(UNIT6, constraints=_good_fun)
    with pytest.raises(ValueError, match="polish"):
        BayesianOptimizer(UNIT6, constraints=band6(), polish=0)
    for bad in (0.0, -1e-7, math.nan, True):
        with pytest.raises(ValueError, match="polish_ftol"):
            BayesianOptimizer(UNIT6, constraints=band6(), polish_ftol=bad)


def test_polish_ftol_is_used_and_kept_in_the_state():
    """A looser SLSQP ftol changes the polish, is kept by state()/from_state(), and a state
    without the key (written before it existed) is read as the old 1e-9."""
    a = _run(BayesianOptimizer(UNIT6, seed=5, constraints=band6()), 14)
    b = _run(BayesianOptimizer(UNIT6, seed=5, constraints=band6(), polish_ftol=1e-4), 14)
    assert not np.array_equal(a, b)
    bo = BayesianOptimizer(UNIT6, seed=5, constraints=band6(), polish_ftol=1e-4)
    _run(bo, 12)
    state = json.loads(json.dumps(bo.state()))
    assert state["polish_ftol"] == 1e-4
    assert BayesianOptimizer.from_state(state, constraints=band6()).polish_ftol == 1e-4
    del state["polish_ftol"]
    assert BayesianOptimizer.from_state(state, constraints=band6()).polish_ftol == 1e-9


@pytest.mark.parametrize(
    "fun, match",
    [
        (lambda X: np.zeros((len(X), 1)), r"pair \(g, dg\)"),
        (lambda X: (np.zeros(len(X)), np.zeros((len(X), 1, 6))), r"g of shape \(m, k\)"),
        (lambda X: (np.zeros((len(X) + 1, 1)), np.zeros((len(X), 1, 6))), r"g of shape"),
        (lambda X: (np.zeros((len(X), 1)), np.zeros((len(X), 6))), r"dg of shape \(m, k, d\)"),
        (lambda X: (np.zeros((len(X), 2)), np.zeros((len(X), 1, 6))), r"dg of shape"),
        (lambda X: (["a"] * len(X), None), "numeric arrays"),
    ],
)
def test_bad_constraint_function_output_is_refused(fun, match):
    c = Constraints(fun, _good_sample, name="bad")
    with pytest.raises(ValueError, match=match):
        c.evaluate(np.full((3, 6), 0.5))
    with pytest.raises(ValueError, match=match):
        RandomSearch(UNIT6, constraints=Constraints(fun, _good_sample, name="bad")).ask()


@pytest.mark.parametrize(
    "sample, match",
    [
        (lambda rng, n: rng.random((n, 5)), r"shape \(n', 6\)"),
        (lambda rng, n: rng.random(6), r"shape \(n', 6\)"),
        (lambda rng, n: _good_sample(rng, n + 2), r"n' <= "),
        (lambda rng, n: _good_sample(rng, n) + 2.0, "outside the box"),
        (lambda rng, n: np.full((n, 6), np.nan), "non-finite"),
        (lambda rng, n: rng.random((n, 6)), "infeasible points"),
        (lambda rng, n: "no", "numeric array"),
    ],
)
def test_bad_sampler_output_is_refused(sample, match):
    for opt in (
        RandomSearch(UNIT6, constraints=Constraints(_good_fun, sample)),
        BayesianOptimizer(UNIT6, constraints=Constraints(_good_fun, sample)),
    ):
        with pytest.raises(ValueError, match=match):
            opt.ask()


def test_band_refuses_bad_tolerance():
    for tol in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="tol must be a finite number > 0"):
            band(h_curved, UNIT6, tol)


def test_bench_bo_prints_the_constrained_ask(capsys):
    from arm26.bench import main

    assert main(["bo", "--n", "15", "--iters", "1", "--no-ref", "--pad-us", "5"]) == 0
    out = capsys.readouterr().out
    assert "constrained ask" in out and "padded ms" in out


def test_sequential_slsqp_path_agrees_with_the_lockstep_one(monkeypatch):
    """Without scipy's reverse-communication kernel the public minimize(SLSQP) runs the same
    solves one after another: feasible, and the same maximum to 1e-6."""
    import optim.acquisition as acquisition

    assert acquisition._slsqp_kernel() is not None  # scipy >= 1.16: the lockstep path is used
    bo = BayesianOptimizer(UNIT6, seed=0, constraints=band6())
    _run(bo, 20)
    gp, _ = bo._fit()

    def acq(u, order):
        return acquisition.ucb(gp, u, bo.beta, order=order, exact_hessian=False)

    starts = np.vstack([bo._to_unit(band6().sample(np.random.default_rng(3), 30)),
                        bo._best_unit()])
    lock = maximize_constrained(acq, bo._unit_constraints, starts)
    monkeypatch.setattr(acquisition, "_slsqp_kernel", lambda: None)
    seq = maximize_constrained(acq, bo._unit_constraints, starts)
    for res in (lock, seq):
        assert band6().feasible(bo._from_unit(res.x[None, :]))[0]
    assert seq.value == pytest.approx(lock.value, abs=1e-6)


@pytest.mark.parametrize("factor", [1e-6, 1e6])
def test_constrained_maximum_does_not_depend_on_the_units_of_g(factor):
    """g and factor * g define the same set: same maximum, about the same work (SLSQP sees
    g / |grad g|, so its absolute tolerances do not depend on the units of g)."""
    bo = BayesianOptimizer(UNIT6, seed=1, constraints=band6())
    _run(bo, 20)
    gp, _ = bo._fit()
    from optim.acquisition import ucb

    def acq(u, order):
        return ucb(gp, u, bo.beta, order=order, exact_hessian=False)

    def con_scaled(U):
        g, dg = bo._unit_constraints(U)
        return factor * g, factor * dg

    starts = np.vstack([bo._to_unit(band6().sample(np.random.default_rng(4), 30)),
                        bo._best_unit()])
    ref = maximize_constrained(acq, bo._unit_constraints, starts)
    res = maximize_constrained(acq, con_scaled, starts)
    assert band6().feasible(bo._from_unit(res.x[None, :]))[0]
    assert res.value == pytest.approx(ref.value, abs=1e-7)
    # and at about the same cost (without the scaling, g * 1e6 took 2.7x the evaluations in
    # one of three GP states measured)
    assert res.n_evals <= 1.3 * ref.n_evals


def test_restore_moves_an_end_a_hair_outside_only_a_hair():
    """Ends just outside the curved band come back by a Gauss-Newton step (moving ~1e-9), not
    by bisection towards their starts (which on a curved band can land far away)."""
    from optim.acquisition import _restore

    c = band6()
    rng = np.random.default_rng(8)
    inside = c.sample(rng, 20)
    edge = c.sample(rng, 20)
    v, J = h_curved(edge)
    # move each point onto the edge h = +-tol, then 1e-11 beyond it, along grad h
    sign = np.where(v >= 0, 1.0, -1.0)
    for _ in range(5):
        v, J = h_curved(edge)
        edge = edge - ((v - sign * TOL) / (J**2).sum(axis=1))[:, None] * J
    v, J = h_curved(edge)
    out = edge + (sign * 1e-11 / np.sqrt((J**2).sum(axis=1)))[:, None] * J
    assert not c.feasible(out).any()
    back = _restore(c.evaluate, inside, out, 30)
    assert c.feasible(back).all()
    assert np.abs(back - out).max() < 1e-6


def test_feasible_asks_in_a_box_other_than_the_unit_cube():
    """Bounds [-1, 3] x [10, 10.5] x ...: the constraints live in the original coordinates and
    every ask (design, BO, batches) is feasible there, bit for bit as returned."""
    lo = np.array([-1.0, 10.0, 0.0, -5.0, 2.0, 0.3])
    width = np.array([4.0, 0.5, 1.0, 10.0, 3.0, 0.01])
    bounds = np.stack([lo, lo + width], axis=1)

    def h(X):
        v, J = h_curved((X - lo) / width)
        return v, J / width

    c = band(h, bounds, TOL, name="scaled band")

    def f(x):
        return hartmann6((np.asarray(x) - lo) / width)

    bo = BayesianOptimizer(bounds, seed=0, n_init=5, constraints=c)
    asked = []
    for _ in range(14):
        x = bo.ask()
        asked.append(x)
        bo.tell(x, f(x))
    asked = np.array(asked)
    assert c.feasible(asked).all()
    assert c.feasible(bo.ask_batch(2)).all()
    assert np.all((asked >= bounds[:, 0]) & (asked <= bounds[:, 1]))


def test_an_unusable_slsqp_kernel_is_detected_and_reported(monkeypatch):
    import scipy.optimize._slsqplib as slsqplib

    import optim.acquisition as acquisition

    def broken(*args):
        raise TypeError("signature changed")

    monkeypatch.setattr(acquisition, "_KERNEL", [])
    monkeypatch.setattr(slsqplib, "slsqp", broken)
    with pytest.warns(RuntimeWarning, match="one after another"):
        assert acquisition._slsqp_kernel() is None
    monkeypatch.setattr(acquisition, "_KERNEL", [])
    monkeypatch.undo()
    assert acquisition._slsqp_kernel() is not None


# ---------------------------------------------------------------- min_distance (no repeats)
def _quadratic(x):
    return float(np.sum((np.asarray(x) - 0.3) ** 2))


def _closest_earlier(X: np.ndarray) -> np.ndarray:
    return np.array([np.linalg.norm(X[:i] - X[i], axis=1).min() for i in range(1, len(X))])


@pytest.mark.parametrize("constrained", [False, True])
def test_min_distance_keeps_asks_away_from_the_data(constrained):
    """With beta = 0.01 a noiseless objective makes the UCB re-ask near its incumbent (the
    premise, asserted); min_distance forbids that, in the box and under constraints, and
    survives a state round trip."""
    kw = {"constraints": band6()} if constrained else {}
    run = _run
    f = hartmann6 if constrained else _quadratic
    plain = run(BayesianOptimizer(UNIT6, seed=1, **kw), 40, f)
    # without the option: exact repeats of the incumbent in the box, near-repeats on the band
    assert (_closest_earlier(plain) < (0.02 if constrained else 1e-9)).sum() >= 3
    bo = BayesianOptimizer(UNIT6, seed=1, min_distance=0.02, **kw)
    first = run(bo, 25, f)
    resumed = BayesianOptimizer.from_state(json.loads(json.dumps(bo.state())), **kw)
    rest_a, rest_b = run(bo, 15, f), run(resumed, 15, f)
    np.testing.assert_array_equal(rest_a, rest_b)
    asked = np.vstack([first, rest_a])
    assert _closest_earlier(asked)[9:].min() >= 0.02 * (1 - 1e-12)  # the BO phase
    if constrained:
        assert band6().feasible(asked).all()
    np.testing.assert_array_equal(asked[:10], plain[:10])            # same initial design


def test_min_distance_is_validated():
    for bad in (-1.0, float("nan"), True, "0.1"):
        with pytest.raises(ValueError, match="min_distance"):
            BayesianOptimizer(UNIT6, min_distance=bad)


def test_exact_check_vetoes_what_the_fast_constraint_allows():
    """Constraints(exact=...): a fast ``fun`` that allows a region the exact check forbids (as
    the arm's local rest-posture solves can): no BO proposal lies there, design included."""
    c = band6()
    free = _run(BayesianOptimizer(UNIT6, seed=4, constraints=c), 30)
    cut = float(np.median(free[10:, 0]))  # half of where BO goes without the check

    def exact(X):
        return np.asarray(X)[:, 0] <= cut

    def sample(rng, n):
        S = c.sample(rng, 4 * n)
        return S[exact(S)][:n]

    assert not exact(free[10:]).all()    # the premise: without the check BO goes there
    vetoed = Constraints(c.fun, sample, name="band, x0 <= cut", exact=exact)
    asked = _run(BayesianOptimizer(UNIT6, seed=4, constraints=vetoed), 30)
    assert c.feasible(asked).all() and exact(asked).all()
    assert len({tuple(x) for x in asked}) == 30
    with pytest.raises(ValueError, match="exact"):
        Constraints(c.fun, sample, exact=3)
