"""The rest-posture map (arm26.rest) and the task feasible set (arm26.feasible)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import arm26
from arm26.equilibrium import relaxed_start
from arm26.feasible import PROJECTION_TOL, feasible_set
from arm26.rest import (
    limit_torque,
    rest_alternatives,
    rest_posture,
    rest_postures,
)
from arm26.tasks import PointToManifold, PointToPoint

# Stimulations whose rest postures are checked against the simulator in the default suite:
# seeded random ones plus two that end against a joint limit.
U_CHECK = np.vstack([np.random.default_rng(7).uniform(size=(6, 6)),
                     [[0.0, 0.9, 0.0, 0.1, 0.0, 0.4],    # shoulder driven back
                      [0.1, 0.0, 0.0, 1.0, 0.0, 0.6]]])  # elbow extended


def _mujoco_qacc(model, r) -> np.ndarray:
    """MuJoCo's forward dynamics at the rest posture with the static muscle forces applied."""
    m = model.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = r.q
    d.qvel[:] = 0.0
    d.ctrl[model.actuator_ids] = -r.f_mtu
    mujoco.mj_forward(m, d)
    return d.qacc.copy()


@pytest.mark.parametrize("which", ["default", "setA"])
def test_limit_torque_is_mujocos_at_rest(which, default_model, setA_model):
    model = default_model if which == "default" else setA_model
    m = model.mj_model
    d = mujoco.MjData(m)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    postures = [[lo[0] - 3e-3, 1.0], [0.5, lo[1] - 4e-4], [0.5, hi[1] + 1e-2],
                [lo[0] - 2e-4, hi[1] + 7e-4], [lo[0] - 5e-4, 0.3], [0.3, 1.0]]
    for q in postures:
        d.qpos[:] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        d.qacc[:] = 0.0
        mujoco.mj_inverse(m, d)  # qfrc_constraint at zero velocity and acceleration
        np.testing.assert_allclose(limit_torque(model, q), d.qfrc_constraint, rtol=1e-10,
                                   atol=1e-12)


def test_rest_posture_of_u0_is_the_start(default_model):
    start = relaxed_start(default_model)
    r = rest_posture(default_model, start.u0)
    np.testing.assert_allclose(r.q, start.q, atol=1e-8)
    np.testing.assert_allclose(r.l_ce, start.l_ce0, rtol=1e-8)
    assert r.ok and not r.at_limit


@pytest.mark.parametrize("i", range(len(U_CHECK)))
def test_rest_posture_is_an_equilibrium_of_the_simulated_arm(default_model, i):
    r = rest_posture(default_model, U_CHECK[i])
    assert r.converged and r.physical
    assert np.abs(r.residual).max() < 1e-7
    # MuJoCo's own dynamics (tendon forces, gravity, the constraint solver's limit forces)
    # leave the arm at rest there
    assert np.abs(_mujoco_qacc(default_model, r)).max() < 1e-5
    assert r.stable == bool(r.stiffness[0] > 0)


def test_limit_postures_are_flagged(default_model):
    R = rest_postures(default_model, U_CHECK[-2:])
    assert R.limit[0].tolist() == [-1, 0]  # shoulder on its lower limit
    assert R.limit[1].tolist() == [0, -1]  # elbow on its lower limit (extended)
    assert R.at_limit.all() and R.ok.all()


def test_batch_equals_single(default_model):
    R = rest_postures(default_model, U_CHECK[:4])
    for i in range(4):
        r = rest_posture(default_model, U_CHECK[i])
        np.testing.assert_array_equal(r.q, R.q[i])
        np.testing.assert_array_equal(r.dhand_du, R.dhand_du[i])


def test_results_do_not_depend_on_batch_order(default_model):
    a = rest_postures(default_model, U_CHECK)
    b = rest_postures(default_model, U_CHECK[::-1])
    np.testing.assert_array_equal(a.q, b.q[::-1])
    np.testing.assert_array_equal(a.dhand_du, b.dhand_du[::-1])


@pytest.fixture(scope="module")
def free_postures(default_model):
    """Stimulations whose rest posture is a regular equilibrium (stable, off the limits)."""
    U = np.random.default_rng(11).uniform(0.05, 0.95, size=(20, 6))
    R = rest_postures(default_model, U)
    return U[R.ok & ~R.at_limit][:4]


@pytest.mark.parametrize("i", [0, 1, 2, 3])
def test_derivatives_match_finite_differences(default_model, free_postures, i):
    u = free_postures[i]
    r = rest_posture(default_model, u)
    h = 1e-5
    fd_q = np.zeros((2, 6))
    fd_hand = np.zeros((2, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        rp = rest_posture(default_model, u + e, q_init=r.q)
        rm = rest_posture(default_model, u - e, q_init=r.q)
        fd_q[:, j] = (rp.q - rm.q) / (2 * h)
        fd_hand[:, j] = (rp.hand - rm.hand) / (2 * h)
    scale_q = np.abs(fd_q).max()
    scale_h = np.abs(fd_hand).max()
    assert np.abs(r.dq_du - fd_q).max() <= 1e-5 * scale_q
    assert np.abs(r.dhand_du - fd_hand).max() <= 1e-5 * scale_h


@pytest.mark.parametrize("i", [0, 3, 6, 7])
def test_rest_posture_matches_the_simulated_end(default_model, i):
    """The hand of a movement simulated until at rest ends where the map says (<= 1 mm)."""
    u = U_CHECK[i]
    r = rest_posture(default_model, u)
    traj = arm26.simulate(default_model, u, time_cap=60.0)
    assert traj.status == "ok"
    assert np.linalg.norm(traj.hand[-1] - r.hand) <= 1e-3


def test_set_a_model(setA_model):
    u = U_CHECK[1]
    r = rest_posture(setA_model, u)
    assert r.ok
    assert np.abs(_mujoco_qacc(setA_model, r)).max() < 1e-5
    traj = arm26.simulate(setA_model, u, time_cap=60.0)
    assert np.linalg.norm(traj.hand[-1] - r.hand) <= 1e-3


def test_multistable_stimulation_lists_both_rest_postures(default_model):
    # found by the validation (docs/model.md): the continuation follows the shoulder back to
    # -58 deg, the simulated movement ends at -30 deg; both are stable rest postures
    u = np.array([0.0, 0.9, 0.0, 0.1, 0.0, 0.4])
    alts = rest_alternatives(default_model, u)
    assert len(alts) >= 1 and alts.ok.all()
    np.testing.assert_allclose(alts.q[0], rest_posture(default_model, u).q)
    # every alternative is itself an equilibrium of the simulated arm
    for k in range(len(alts)):
        assert np.abs(_mujoco_qacc(default_model, alts[k])).max() < 1e-5


@pytest.mark.parametrize("bad, match", [
    ([0.1] * 5, "6 entries"), ([0.1] * 5 + [1.2], r"\[0, 1\]"), ([np.nan] * 6, "finite")])
def test_bad_stimulation(default_model, bad, match):
    with pytest.raises(ValueError, match=match):
        rest_posture(default_model, bad)


# -- the feasible set ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bar_set(default_model):
    return feasible_set(default_model, PointToManifold.for_model(default_model))


def test_projection_lands_on_the_bar(bar_set, default_model):
    rng = np.random.default_rng(3)
    done = 0
    for _ in range(6):
        u = rng.uniform(size=6)
        p = bar_set.project(u)
        if not p.success:
            assert p.message
            continue
        done += 1
        assert abs(p.miss) <= PROJECTION_TOL
        assert p.u.min() >= 0.0 and p.u.max() <= 1.0
        r = rest_posture(default_model, p.u)
        assert abs(r.hand[0] - bar_set.target[0]) <= PROJECTION_TOL
    assert done >= 4


def test_sampler_points_are_feasible(bar_set):
    S = bar_set.sample(np.random.default_rng(0), 8)
    assert S.shape == (8, 6)
    assert np.all(bar_set.feasible(S))
    assert np.abs(bar_set.miss(S)).max() <= PROJECTION_TOL
    S2 = bar_set.sample(np.random.default_rng(0), 8)
    np.testing.assert_array_equal(S, S2)  # deterministic given the generator


def test_constraint_signs_and_gradients(bar_set):
    U = np.random.default_rng(1).uniform(size=(5, 6))
    g, dg = bar_set.constraint(U)
    miss = bar_set.miss(U)
    np.testing.assert_allclose(g[:, 0], miss - bar_set.tol)
    np.testing.assert_allclose(g[:, 1], -miss - bar_set.tol)
    assert dg.shape == (5, 2, 6)


def test_point_task_projection(default_model):
    task = PointToPoint(target=(0.45, -0.1))
    fs = feasible_set(default_model, task)
    S = fs.sample(np.random.default_rng(2), 3)
    assert len(S) == 3
    assert fs.miss(S).max() <= PROJECTION_TOL


def test_reachable_heights(bar_set):
    z_min, z_max, u_min, u_max = bar_set.heights(np.random.default_rng(0), starts=3)
    assert z_min < z_max
    for u, z in ((u_min, z_min), (u_max, z_max)):
        r = rest_posture(bar_set.model, u)
        assert abs(r.hand[1] - z) < 1e-6 and abs(r.hand[0] - bar_set.target[0]) <= 1e-6


def test_unreachable_bar_is_reported(default_model):
    fs = feasible_set(default_model, PointToManifold.for_model(default_model, bar_distance=2.0))
    p = fs.project(np.full(6, 0.5))
    assert not p.success and p.message
    with pytest.raises(ValueError, match="no stimulation in .* brings the hand to rest on the bar"):
        fs.heights(np.random.default_rng(0), starts=1)


@pytest.mark.parametrize("tol", [0.0, -1e-3, np.nan])
def test_bad_tolerance(default_model, tol):
    with pytest.raises(ValueError, match="tol must be a positive"):
        feasible_set(default_model, PointToManifold.for_model(default_model), tol)
