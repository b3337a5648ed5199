"""Simulator: invariants, batch == single, determinism, geometry swap, bad input."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import arm26
from arm26.equilibrium import relaxed_start, static_state
from arm26.trajectory import TIME_SERIES

GENTLE_U = [0.15, 0.05, 0.25, 0.05, 0.2, 0.05]


@pytest.fixture(scope="module")
def rng_u():
    return np.random.default_rng(7).uniform(size=(4, 6))


def test_relaxed_start_balances_gravity(default_model):
    rs = relaxed_start(default_model)
    st = rs.statics
    # joint statics hold: muscle torques equal the gravity torques of model_spec 5.6
    np.testing.assert_allclose(st.gravity, [2.8973835, 2.8973835], rtol=1e-6)
    np.testing.assert_allclose(st.residual, 0.0, atol=1e-6)
    assert np.all((st.lam >= 0.85) & (st.lam <= 1.05)), st.lam
    assert np.all(rs.u0 >= 0.0) and np.all(rs.u0 <= 1.0)
    # minimum sum: no feasible u with a smaller sum nearby (perturb the active ones down)
    active = rs.u0 > 1e-6
    assert active.any()
    lower = rs.u0.copy()
    lower[active] *= 0.99
    assert np.abs(static_state(default_model, rs.q, lower).residual).max() > 1e-3


def test_relaxed_start_stays_still(default_model):
    """Holding u = u0 for 2 s keeps the hand within 0.1 mm of its start (model_spec 3.6)."""
    rs = relaxed_start(default_model)
    tr = arm26.simulate(default_model, rs.u0, duration=2.0)
    assert tr.ok
    drift = np.linalg.norm(tr.hand - tr.hand[0], axis=1).max()
    assert drift < 1e-4, drift
    np.testing.assert_allclose(tr.gamma, np.broadcast_to(rs.u0, tr.gamma.shape), atol=1e-12)


def test_movement_settles_with_status_and_time(default_model):
    tr = arm26.simulate(default_model, GENTLE_U)
    assert tr.status == "ok" and tr.settle_time is not None
    assert 0.1 < tr.settle_time <= tr.t[-1]
    # at rest by the PAPER.md criterion, and it really moved before
    assert tr.hand_speed[-1] < 1e-4
    assert tr.hand_speed.max() > 0.1
    assert tr.t[0] == 0.0 and np.allclose(np.diff(tr.t), 0.002)
    # the stimulation steps at t = 0: calcium follows 1 - exp(-m t) towards u (spec 5.3)
    m_act = default_model.params["m_act"]
    expect = GENTLE_U + (tr.u0 - GENTLE_U) * np.exp(-np.outer(tr.t, m_act))
    np.testing.assert_allclose(tr.gamma, expect, atol=1e-6)


def test_fixed_duration(default_model):
    tr = arm26.simulate(default_model, GENTLE_U, duration=0.5)
    assert tr.status == "ok" and tr.settle_time is None
    assert tr.t[-1] == pytest.approx(0.5) and tr.n == 251


def test_trajectory_fields_and_torques(default_model):
    tr = arm26.simulate(default_model, GENTLE_U, duration=0.3)
    for name, (trail, _unit) in TIME_SERIES.items():
        arr = getattr(tr, name)
        width = {"j": 2, "m": 6}
        shape = (tr.n,) + tuple(width.get(t, t) for t in trail)
        assert arr.shape == shape, name
        assert np.all(np.isfinite(arr)), name
    # net joint torques are -J^T F with MuJoCo's tendon Jacobian at each sample
    m = default_model.mj_model
    d = mujoco.MjData(m)
    for i in (0, tr.n // 2, tr.n - 1):
        d.qpos[:] = tr.q[i]
        d.qvel[:] = tr.qd[i]
        mujoco.mj_forward(m, d)
        from arm26.equilibrium import tendon_jacobian
        jac = tendon_jacobian(m, d)[default_model.tendon_ids]
        np.testing.assert_allclose(tr.tau[i], -jac.T @ tr.f_mtu[i], rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(tr.l_mtu[i], d.ten_length[default_model.tendon_ids],
                                   rtol=1e-12)
        np.testing.assert_allclose(tr.hand[i], d.site_xpos[default_model.hand_site_id][[0, 2]],
                                   atol=1e-12)
        # qdd is MuJoCo's forward dynamics under the muscle forces of the sample
        d.ctrl[default_model.actuator_ids] = -tr.f_mtu[i]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(tr.qdd[i], d.qacc, rtol=1e-8, atol=1e-8)
    # hand velocity is the time derivative of the hand position, away from the joint limits
    # (this stimulation flexes the elbow into its soft limit: an impact within one sample)
    dv = np.gradient(tr.hand, tr.t, axis=0)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    free = np.all((tr.q > lo + 0.1) & (tr.q < hi - 0.1), axis=1)
    free[:5] = free[-5:] = False
    free &= np.convolve(free, np.ones(5), "same") == 5  # two samples of margin either side
    assert free.sum() > 50
    err = np.abs(dv[free] - tr.hand_vel[free]).max()
    assert err < 2e-3 * np.abs(tr.hand_vel).max(), err


def test_batch_equals_single(default_model, rng_u):
    batch = arm26.simulate_batch(default_model, rng_u, time_cap=1.0)
    for u, b in zip(rng_u, batch, strict=True):
        s = arm26.simulate(default_model, u, time_cap=1.0)
        assert b.status == s.status and b.n == s.n
        assert b.max_abs_difference(s) <= 1e-12
    fixed = arm26.simulate_batch(default_model, rng_u[:2], duration=0.4, nthread=1)
    for u, b in zip(rng_u[:2], fixed, strict=True):
        assert b.max_abs_difference(arm26.simulate(default_model, u, duration=0.4)) <= 1e-12


def test_deterministic(default_model):
    a = arm26.simulate(default_model, GENTLE_U, duration=0.5)
    b = arm26.simulate(default_model, GENTLE_U, duration=0.5)
    assert a.max_abs_difference(b) == 0.0
    c, d = arm26.simulate_batch(default_model, [GENTLE_U, GENTLE_U], duration=0.5)
    assert c.max_abs_difference(d) == 0.0 and c.max_abs_difference(a) == 0.0


def test_passive_arm_conserves_energy(tmp_path):
    """Muscle forces off and no joint limits: kinetic + potential energy is conserved
    (model_spec 7, item 14) by the integrator to its tolerance."""
    xml = arm26.load_model().xml.replace('limited="true"', 'limited="false"')
    path = tmp_path / "nolimits.xml"
    path.write_text(xml)
    model = arm26.load_model(path)
    tr = arm26.simulate(model, np.zeros(6), duration=1.0, muscle_forces=False, rtol=1e-8)
    assert tr.ok
    m = model.mj_model
    m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_ENERGY)
    d = mujoco.MjData(m)
    energy = []
    for q, qd in zip(tr.q, tr.qd, strict=True):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        energy.append(d.energy.sum())
    energy = np.array(energy)
    assert np.ptp(tr.q[:, 1]) > 0.5  # it really swung
    assert np.ptp(energy) < 1e-5 * np.abs(tr.qd).max() ** 2, np.ptp(energy)


def test_geometry_swap_simulates(setA_model):
    """A second conforming MJCF (segment set A, its own paths) loads and simulates unchanged."""
    tr = arm26.simulate(setA_model, GENTLE_U, time_cap=2.0)
    assert not tr.status.startswith("failed")
    assert setA_model.arm_length == pytest.approx(0.309 + 0.333)
    drift = arm26.simulate(setA_model, relaxed_start(setA_model).u0, duration=1.0)
    assert np.linalg.norm(drift.hand - drift.hand[0], axis=1).max() < 1e-4
    a, = arm26.simulate_batch(setA_model, [GENTLE_U], time_cap=2.0)
    assert a.max_abs_difference(tr) <= 1e-12


@pytest.mark.parametrize("u, match", [
    ([0.1] * 5, "6 entries"),
    ([0.1] * 7, "6 entries"),
    ([0.1, 0.1, np.nan, 0.1, 0.1, 0.1], "finite"),
    ([0.1, 0.1, 1.2, 0.1, 0.1, 0.1], r"\[0, 1\]"),
    ([0.1, -0.01, 0.1, 0.1, 0.1, 0.1], r"\[0, 1\]"),
])
def test_bad_stimulation(default_model, u, match):
    with pytest.raises(ValueError, match=match):
        arm26.simulate(default_model, u)


@pytest.mark.parametrize("kwargs, match", [
    ({"duration": -1.0}, "duration"),
    ({"duration": float("nan")}, "duration"),
    ({"rtol": 0.0}, "rtol"),
    ({"sample_dt": 0.0}, "sample_dt"),
    ({"time_cap": -2.0}, "time_cap"),
    ({"timestep": "fast"}, "timestep"),
])
def test_bad_options(default_model, kwargs, match):
    with pytest.raises(ValueError, match=match):
        arm26.simulate(default_model, GENTLE_U, **kwargs)


def test_batch_shape_errors(default_model):
    with pytest.raises(ValueError, match="n_episodes"):
        arm26.simulate_batch(default_model, GENTLE_U)
    with pytest.raises(ValueError, match="use simulate_batch"):
        arm26.simulate(default_model, [GENTLE_U, GENTLE_U])
    assert arm26.simulate_batch(default_model, np.zeros((0, 6))) == []


def test_failure_is_a_status_not_an_exception(default_model):
    """A state outside the physical range ends the episode with a failure status."""
    from arm26 import sim

    plan = sim._plan(default_model, 0.1, 1e-6, None, 0.002, 5.0, 1e-4, 0.02, 0.5, True)
    buf = {k: v[0] for k, v in plan.buffers(1).items()}
    buf["YS"][4 + 6 + 2] = -0.01  # a negative CE length for MEF
    m = plan.m
    d = mujoco.MjData(m)
    d.qpos[:] = buf["YS"][:2]
    u = np.asarray(GENTLE_U)
    sim._run_episode(m._address, d._address, plan.max_evals, plan.P, u,
                     buf["Y0"], buf["YS"], buf["K"], buf["SCR"], plan.tid, plan.aid, plan.cols,
                     d.ten_length, d.ten_velocity, d.ten_J, plan.jidx, d.sensordata, d.qpos,
                     d.qvel, d.qacc, d.ctrl, buf["rec"], buf["ist"], buf["fst"], plan.iopt,
                     plan.fopt)
    tr = plan.trajectory(u, buf["rec"], buf["ist"])
    assert tr.status == "failed:nonphysical"


def test_recorded_settings_name_the_integrator_and_old_records_mean_the_old_defaults(
        default_model):
    """Trajectories record the integrator's settings by value; a record that names neither
    (made before the defaults changed on 2026-12-17) is re-made with LEGACY_SETTINGS, by a
    resumed run (experiment._simulate) and by replay --verify (simulation_settings)."""
    from arm26 import sim
    from arm26.experiment import _simulate
    from arm26.recording.verify import simulation_settings

    u = [0.3, 0.1, 0.2, 0.1, 0.3, 0.1]
    tr = arm26.simulate(default_model, u, duration=0.05)
    assert (tr.meta["rtol"], tr.meta["timestep"]) == (sim.DEFAULT_RTOL, sim.DEFAULT_MAX_STEP)
    assert (sim.DEFAULT_RTOL, sim.DEFAULT_MAX_STEP) == (1e-7, 0.02)
    assert sim.LEGACY_SETTINGS == {"rtol": 1e-6, "timestep": 0.005}
    [(old, seconds)] = _simulate(default_model, np.array([u]), 0.05, {})
    assert seconds > 0.0
    assert (old.meta["rtol"], old.meta["timestep"]) == (1e-6, 0.005)
    assert old.meta["steps"] != tr.meta["steps"]                  # the settings took effect
    tr.meta.update(rtol=1e-6, timestep=None)                     # as a file of before records it
    assert simulation_settings(tr)["timestep"] == 0.005
    assert sim.recorded_settings({"time_cap": 2.0}) == {"time_cap": 2.0, **sim.LEGACY_SETTINGS}
    assert sim.named_settings({"time_cap": 2.0}) == {"time_cap": 2.0, "rtol": 1e-7,
                                                     "timestep": 0.02}
    assert sim.recorded_settings({"rtol": 3e-7, "timestep": 0.01}) == {"rtol": 3e-7,
                                                                      "timestep": 0.01}


def test_a_rejected_trial_stage_with_a_bad_force_leaves_mujoco_silent(capfd, monkeypatch,
                                                                      tmp_path):
    """A stimulation whose integration tries a stage with non-finite muscle forces (seed 0,
    draw 114 of uniform^3): arm26 zeroes every control there as MuJoCo's mj_fwdActuation would,
    so MuJoCo neither prints "Nan, Inf or huge value in CTRL ... unstable" (it did, once per
    MjData, before) nor appends it to a MUJOCO_LOG.TXT in the working directory."""
    monkeypatch.chdir(tmp_path)
    u = np.random.default_rng(0).uniform(size=(150, 6))[114] ** 3
    model = arm26.load_model()                    # a fresh MjData: MuJoCo warns once per one
    traj = arm26.simulate(model, u, threads=1)
    assert traj.status in ("ok", "not_settled") and traj.meta["rejected_steps"] > 0
    assert arm26.simulate(model, u, threads=2).q.tobytes() == traj.q.tobytes()
    captured = capfd.readouterr()
    assert "CTRL" not in captured.err + captured.out
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
