"""The nine costs of Table 1 and J_total (arm26/costs.py).

Closed forms on analytic trajectories, invariances, the registry (user costs, module:function),
convergence with the simulation time step and the reference table of docs/costs.md.
"""

from __future__ import annotations

import importlib.util
import re
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from test_features import grid, synthetic_trajectory

from arm26 import costs
from arm26.features import compute_features
from arm26.tasks import PointToManifold, PointToPoint

REPO = Path(__file__).resolve().parents[1]
TABLE1 = ("acc", "hj", "aj", "t", "tc", "en", "eff", "je", "jee")
DT = 0.002  # the simulator's default sampling


# --- analytic trajectories ------------------------------------------------------------------

def min_jerk(T=0.5, start=(0.26, -0.33), end=(0.50, -0.05), dt=DT, rest=0.0):
    """Minimum-jerk straight hand path (Flash & Hogan 1985), optionally with rest before/after."""
    t = grid(T + 2 * rest, dt)
    tau = np.clip((t - rest) / T, 0.0, 1.0)[:, None]
    start, end = np.asarray(start), np.asarray(end)
    D = end - start
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    sd = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T
    return synthetic_trajectory(t, hand=start + s * D, hand_vel=sd * D), float(np.hypot(*D))


def shoulder_rotation(alpha=8.0, T=0.5, elbow=np.pi / 2, torque=(2.0, 3.0), l1=0.335, l2=0.263):
    """Pure shoulder rotation psi = alpha t^2 / 2 at fixed elbow, constant torques."""
    t = grid(T, DT)
    psi, psid = 0.5 * alpha * t**2, alpha * t
    q = np.column_stack([psi, np.full_like(t, elbow)])
    qd = np.column_stack([psid, np.zeros_like(t)])
    qdd = np.column_stack([np.full_like(t, alpha), np.zeros_like(t)])
    a = psi + elbow
    hand = np.column_stack([l1 * np.sin(psi) + l2 * np.sin(a), -l1 * np.cos(psi) - l2 * np.cos(a)])
    hand_vel = np.column_stack([l1 * np.cos(psi) + l2 * np.cos(a),
                                l1 * np.sin(psi) + l2 * np.sin(a)]) * psid[:, None]
    tau = np.tile(torque, (t.size, 1))
    traj = synthetic_trajectory(t, q=q, qd=qd, qdd=qdd, hand=hand, hand_vel=hand_vel, tau=tau)
    r2 = l1**2 + l2**2 + 2 * l1 * l2 * np.cos(elbow)
    return traj, r2


def sines(T=0.6, dt=DT, k=1.0, scale=1.0):
    """Joints and torques as sinusoids (played k times slower, torques scaled by ``scale``)."""
    t = grid(T * k, dt * k)
    w = np.array([7.0, 11.0]) / k
    a = np.array([0.4, 0.9])
    arg = np.outer(t, w) + np.array([0.3, -1.1])
    q, qd, qdd = a * np.sin(arg), a * w * np.cos(arg), -a * w**2 * np.sin(arg)
    tau = scale * np.column_stack([3.0 * np.sin(arg[:, 0]) + 1.0, -2.0 * np.cos(arg[:, 1])])
    return synthetic_trajectory(t, q=q, qd=qd, qdd=qdd, hand=0.1 * q, hand_vel=0.1 * qd,
                                tau=tau, u=np.linspace(0.1, 0.6, 6))


def reverse(traj):
    """The same movement played backwards: positions mirrored in time, velocities negated."""
    def flip(x, sign=1.0):
        return sign * x[::-1].copy()

    return synthetic_trajectory(traj.t, q=flip(traj.q), qd=flip(traj.qd, -1), qdd=flip(traj.qdd),
                                hand=flip(traj.hand), hand_vel=flip(traj.hand_vel, -1),
                                tau=flip(traj.tau), u=traj.u)


def test_registry_has_table1_keys():
    assert tuple(costs.BUILTIN) == TABLE1
    assert all(k in costs.COSTS for k in TABLE1)


def test_hand_jerk_of_minimum_jerk_path():
    """hj = 720 D^2 / T^5 for a minimum-jerk path of length D and duration T."""
    T = 0.5
    traj, D = min_jerk(T=T)
    assert costs.j_opt("hj", traj) == pytest.approx(720 * D**2 / T**5, rel=1e-3)
    # the jerk of a minimum-jerk path jumps from 0 to 60 D / T^3 at onset; at the ends of the
    # record the one-sided stencils resolve the jump (above), but a jump *inside* the record
    # (rest before and after) is smeared over one sample: first-order error, still small
    traj_rest, _ = min_jerk(T=T, rest=0.1)
    assert costs.j_opt("hj", traj_rest) == pytest.approx(720 * D**2 / T**5, rel=2e-2)


def test_pure_rotation_costs():
    alpha, T, tau = 8.0, 0.5, (2.0, 3.0)
    traj, r2 = shoulder_rotation(alpha=alpha, T=T, torque=tau)
    assert costs.j_opt("acc", traj) == pytest.approx(alpha**2 * T, rel=1e-12)
    assert costs.j_opt("aj", traj) == pytest.approx(0.0, abs=1e-9)
    # |jerk|^2 = r^2 (9 alpha^4 t^2 + alpha^6 t^6) for a rigid rotation at constant alpha
    hj = r2 * (3 * alpha**4 * T**3 + alpha**6 * T**7 / 7)
    assert costs.j_opt("hj", traj) == pytest.approx(hj, rel=1e-3)
    # constant torque: t = (tau1^2 + tau2^2) T, tc = 0; work on the shoulder only
    assert costs.j_opt("t", traj) == pytest.approx((tau[0] ** 2 + tau[1] ** 2) * T, rel=1e-12)
    assert costs.j_opt("tc", traj) == pytest.approx(0.0, abs=1e-9)
    assert costs.j_opt("en", traj) == pytest.approx(tau[0] * alpha * T**2 / 2, rel=1e-5)


def test_sine_closed_forms_and_effort():
    T = 0.6
    traj = sines(T=T)
    w, a = np.array([7.0, 11.0]), np.array([0.4, 0.9])
    ph = np.array([0.3, -1.1])

    def sq_cos_integral(amp, om, p):  # int_0^T (amp cos(om t + p))^2 dt
        return amp**2 * (T / 2 + (np.sin(2 * (om * T + p)) - np.sin(2 * p)) / (4 * om))

    aj = sum(sq_cos_integral(a[j] * w[j] ** 3, w[j], ph[j]) for j in range(2))
    acc = sum(sq_cos_integral(a[j] * w[j] ** 2, w[j], ph[j] + np.pi / 2) for j in range(2))
    tc = (sq_cos_integral(3.0 * w[0], w[0], ph[0])
          + sq_cos_integral(2.0 * w[1], w[1], ph[1] - np.pi / 2))
    assert costs.j_opt("aj", traj) == pytest.approx(aj, rel=2e-3)
    assert costs.j_opt("acc", traj) == pytest.approx(acc, rel=1e-4)
    assert costs.j_opt("tc", traj) == pytest.approx(tc, rel=2e-3)
    assert costs.j_opt("eff", traj) == pytest.approx(np.sum(np.linspace(0.1, 0.6, 6) ** 2))


def test_hybrids_are_their_table1_sums():
    traj = sines()
    en, acc, aj, eff = (costs.j_opt(k, traj) for k in ("en", "acc", "aj", "eff"))
    assert costs.j_opt("je", traj) == pytest.approx(en + 1e-3 * acc, rel=1e-12)
    assert costs.j_opt("jee", traj) == pytest.approx(en + 1e-3 * acc + eff, rel=1e-12)
    assert costs.j_opt("je", traj, smoothness="jerk") == pytest.approx(en + 1e-3 * aj)
    assert costs.j_opt("jee", traj, smoothness="jerk") == pytest.approx(en + 1e-3 * aj + eff)
    with pytest.raises(ValueError, match="smoothness must be one of acc, jerk"):
        costs.j_opt("je", traj, smoothness="snap")
    with pytest.raises(ValueError, match="does not accept"):
        costs.j_opt("acc", traj, smoothness="jerk")


# --- invariances ----------------------------------------------------------------------------

def test_time_reversal_invariance():
    traj = sines()
    back = reverse(traj)
    for k in TABLE1:
        assert costs.j_opt(k, back) == pytest.approx(costs.j_opt(k, traj), rel=1e-10), k


def test_joint_order_invariance():
    traj = sines()
    f = compute_features(traj)
    swapped = synthetic_trajectory(traj.t, q=traj.q[:, ::-1], qd=traj.qd[:, ::-1],
                                   qdd=traj.qdd[:, ::-1], hand=traj.hand, hand_vel=traj.hand_vel,
                                   tau=traj.tau[:, ::-1], u=traj.u)
    for k in TABLE1:
        assert costs.j_opt(k, swapped) == pytest.approx(costs.COSTS[k](f), rel=1e-12), k


def test_scaling_of_units_and_time():
    """Torque units scale t, tc by c^2 and en by c; playing the movement k times slower scales
    each cost by its power of time (acc k^-3, aj k^-5, hj k^-5, t k, tc k^-1, en k^0)."""
    base, c, k = sines(), 2.5, 1.7
    big, slow = sines(scale=c), sines(k=k)
    j = {name: costs.j_opt(name, base) for name in TABLE1}
    assert costs.j_opt("t", big) == pytest.approx(c**2 * j["t"], rel=1e-12)
    assert costs.j_opt("tc", big) == pytest.approx(c**2 * j["tc"], rel=1e-12)
    assert costs.j_opt("en", big) == pytest.approx(c * j["en"], rel=1e-12)
    powers = {"acc": -3, "aj": -5, "hj": -5, "t": 1, "tc": -1, "en": 0}
    for name, p in powers.items():
        assert costs.j_opt(name, slow) == pytest.approx(k**p * j[name], rel=1e-9), name
    # hand in millimetres instead of metres: hj x 1e6
    traj_m, _ = min_jerk()
    traj_mm = synthetic_trajectory(traj_m.t, hand=1e3 * traj_m.hand,
                                   hand_vel=1e3 * traj_m.hand_vel)
    assert costs.j_opt("hj", traj_mm) == pytest.approx(1e6 * costs.j_opt("hj", traj_m))


# --- J_total, terms -------------------------------------------------------------------------

def test_total_and_terms():
    traj, _ = min_jerk(end=(0.45, 0.0))
    task = PointToManifold(bar_x=0.5)
    for k in TABLE1:
        J = costs.j_opt(k, traj)
        assert costs.total(k, traj, task) == pytest.approx(0.0025 + 0.01 * J), k
        d = costs.terms(k, traj, task)
        assert d["J_total"] == pytest.approx(costs.total(k, traj, task))
        assert d["constraint"] == pytest.approx(d["position"] + d["terminal_velocity"])
        assert d["J_opt"] == pytest.approx(J)
        assert all(isinstance(v, float) for v in d.values())
    d = costs.terms("jee", sines(), PointToPoint(target=(0.0, 0.0)))
    assert d["en"] + d["smoothness"] + d["eff"] == pytest.approx(d["J_opt"])
    assert costs.terms("acc", sines(), task)["acc"] == pytest.approx(costs.j_opt("acc", sines()))


def test_unknown_cost_lists_valid_keys():
    with pytest.raises(ValueError, match="unknown cost 'jerk'; valid keys: acc, hj, aj, t, tc"):
        costs.total("jerk", sines(), PointToManifold(bar_x=0.5))


# --- user costs -----------------------------------------------------------------------------

@pytest.fixture
def clean_registry():
    before = dict(costs.COSTS)
    yield
    costs.COSTS.clear()
    costs.COSTS.update(before)


def peak_hand_speed(f):
    return float(np.max(np.hypot(f.hand_vel[:, 0], f.hand_vel[:, 1])))


def test_register_user_cost(clean_registry):
    assert costs.register("peak", peak_hand_speed) == "peak"
    traj, _ = min_jerk(T=0.5)
    task = PointToManifold(bar_x=0.5)
    expected = peak_hand_speed(compute_features(traj))
    assert costs.j_opt("peak", traj) == pytest.approx(expected)
    assert costs.total("peak", traj, task) == pytest.approx(task.constraint(traj) + 0.01 * expected)
    assert costs.terms("peak", traj, task)["peak"] == pytest.approx(expected)
    assert costs.resolve("peak") == "peak"
    costs.register("peak", peak_hand_speed)  # same function again: fine
    with pytest.raises(ValueError, match="already registered"):
        costs.register("peak", lambda f: 0.0)
    costs.register("peak", lambda f: 1.0, overwrite=True)
    assert costs.j_opt("peak", traj) == 1.0
    with pytest.raises(ValueError, match="built-in"):
        costs.register("acc", peak_hand_speed, overwrite=True)
    with pytest.raises(ValueError, match="callable"):
        costs.register("x", 3.0)
    costs.register("bad", lambda f: "high")
    with pytest.raises(ValueError, match="must return a number"):
        costs.j_opt("bad", traj)
    costs.unregister("bad")
    assert "bad" not in costs.COSTS


def test_resolve_module_function(clean_registry, tmp_path, monkeypatch):
    (tmp_path / "my_arm_costs.py").write_text(textwrap.dedent("""
        import numpy as np

        def duration_cost(f):
            return f.duration

        class Namespace:
            @staticmethod
            def torque_peak(f):
                return float(np.max(np.abs(f.tau)))

        not_a_function = 3
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    traj = sines()
    key = costs.resolve("my_arm_costs:duration_cost")
    assert key == "my_arm_costs:duration_cost" and key in costs.COSTS
    assert costs.j_opt(key, traj) == pytest.approx(0.6)
    # total/terms accept the spec directly too
    assert costs.total("my_arm_costs:Namespace.torque_peak", traj, PointToPoint((0, 0))) > 0
    path_spec = f"{tmp_path / 'my_arm_costs.py'}:duration_cost"
    assert costs.j_opt(costs.resolve(path_spec), traj) == pytest.approx(0.6)
    with pytest.raises(ValueError, match="cannot import module 'no_such_module_xyz'"):
        costs.resolve("no_such_module_xyz:f")
    with pytest.raises(ValueError, match="has no attribute 'missing'"):
        costs.resolve("my_arm_costs:missing")
    with pytest.raises(ValueError, match="not callable"):
        costs.resolve("my_arm_costs:not_a_function")
    with pytest.raises(ValueError, match="valid keys"):
        costs.resolve("nonsense")
    sys.modules.pop("my_arm_costs", None)


# --- real simulations -----------------------------------------------------------------------

GENTLE_U = [0.1, 0.05, 0.2, 0.05, 0.3, 0.05]
REFERENCE_U = [0.6, 0.08, 0.03, 0.25, 0.16, 0.1]


def relative_differences(model, u, a_opts, b_opts):
    """|J(a) - J(b)| / |J(b)| for every cost (and je with third derivatives), a and b being
    keyword options of arm26.simulate (integration tolerance or largest step)."""
    import arm26

    def all_costs(traj):
        assert not traj.status.startswith("failed"), traj.status
        out = {k: costs.j_opt(k, traj) for k in TABLE1}
        out["je_jerk"] = costs.j_opt("je", traj, smoothness="jerk")
        return out

    ta, tb = arm26.simulate(model, u, **a_opts), arm26.simulate(model, u, **b_opts)
    # same outcome; the rest criterion may fire one sample apart (the speed crosses 1e-4 m/s
    # within a sample of both runs), which adds ~nothing to the integrals
    assert ta.status == tb.status and abs(ta.n - tb.n) <= 2
    a, b = all_costs(ta), all_costs(tb)
    return {k: abs(a[k] - b[k]) / abs(b[k]) for k in a}


def test_costs_converge_with_the_time_step(default_model):
    """Every cost changes by less than 1 % (the criterion of docs/simulation.md) between largest
    steps 20 ms (the default) and 0.5 ms (2 ms sampling): costs do not depend on the step, even
    for this stimulation, which flexes the elbow into its soft limit (an impact)."""
    rel = relative_differences(default_model, GENTLE_U, {}, {"timestep": 0.0005})
    assert max(rel.values()) < 1e-2, rel


def test_reference_costs_converge_with_the_tolerance(default_model):
    rel = relative_differences(default_model, REFERENCE_U, {"rtol": 1e-7}, {"rtol": 1e-9})
    assert max(rel.values()) < 5e-3, rel


def test_costs_converge_with_the_sampling_interval(default_model):
    """Same simulation (0.25 ms step) recorded every 2, 1 and 0.25 ms: the differentiated costs
    are within 1 % at the default 2 ms sampling and converge at second order."""
    import arm26

    J = {}
    for sample_dt in (0.002, 0.001, 0.00025):
        traj = arm26.simulate(default_model, REFERENCE_U, timestep=0.00025, sample_dt=sample_dt)
        J[sample_dt] = {k: costs.j_opt(k, traj) for k in TABLE1}
    fine = J[0.00025]
    err = {dt: {k: abs(J[dt][k] - fine[k]) / abs(fine[k]) for k in TABLE1} for dt in J}
    assert max(err[0.002].values()) < 1e-2, err[0.002]
    for k in ("hj", "aj", "tc"):
        assert 3.0 < err[0.002][k] / err[0.001][k] < 5.0, (k, err)


def test_derivative_costs_converged_at_the_default_tolerance(default_model):
    """At the default settings every cost is within 1 % of a run at rtol / 8^5 (about 1/8 of
    each step of the fifth-order integrator): the convergence criterion of docs/simulation.md,
    on the stimulations that were hardest for fixed-step integrators (a weakly stimulated,
    stretched SRV)."""
    for u in (REFERENCE_U, [0.33, 0.02, 0.12, 0.27, 0.31, 0.08]):
        rel = relative_differences(default_model, u, {}, {"rtol": 1e-6 / 8**5})
        assert max(rel.values()) < 1e-2, (u, rel)


def test_costs_match_a_tight_reference_at_an_elbow_limit_impact(default_model):
    """docs/simulation.md's convergence study: a random stimulation (seed 7, draw 56) that drives
    the elbow into its soft limit has every cost within 1 % of a run at rtol 1e-8 with steps of
    at most 0.5 ms at the defaults (measured 0.008 %), while the defaults before 2026-12-17
    (sim.LEGACY_SETTINGS: rtol 1e-6, 5 ms) put hj 4.0 % off: the case that changed them."""
    from arm26.sim import LEGACY_SETTINGS, REFERENCE_SETTINGS

    u = np.random.default_rng(7).uniform(size=(100, 6))[56]
    reference = dict(REFERENCE_SETTINGS)
    assert reference == {"rtol": 1e-8, "timestep": 0.0005}      # docs/simulation.md's table
    assert max(relative_differences(default_model, u, {}, reference).values()) < 1e-3
    assert relative_differences(default_model, u, LEGACY_SETTINGS, reference)["hj"] > 0.02


def _load_cost_table():
    spec = importlib.util.spec_from_file_location("cost_table", REPO / "tools" / "cost_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_docs_reference_table_is_current(default_model):
    """docs/costs.md's table of the nine costs matches what the code computes now."""
    doc = (REPO / "docs" / "costs.md").read_text()
    rows = _load_cost_table().compute(default_model, fine=None)
    for row in rows:
        m = re.search(rf"^\| `{re.escape(row['key'])}` \|[^|]*\| ([-+0-9.e]+) \|", doc, re.M)
        assert m, f"no row for {row['key']} in docs/costs.md"
        assert float(m.group(1)) == pytest.approx(row["J_opt"], rel=2e-3), row["key"]
