"""arm26.experiment (one optimisation run) and arm26.plots, in process, with small budgets.

Fixed short durations (0.3 s) keep each episode at ~10 ms; the command line, the figures on
disk and the full default budget are tested in tests/test_run_cli.py.
"""

from __future__ import annotations

import io
import json
import math
import signal
import warnings

import numpy as np
import pytest

from arm26 import costs, simulate
from arm26.experiment import (
    PENALTY_MARGIN,
    PENALTY_NO_FINITE,
    ExperimentInterrupted,
    Progress,
    default_stem,
    load_result,
    resume_experiment,
    run_experiment,
)
from arm26.recording import read_run
from arm26.tasks import PointToManifold, PointToPoint

SHORT = 0.3   # fixed episode duration of these tests [s]


def _run(model, tmp_path, **kw):
    kw = {"cost": "je", "iters": 3, "n_init": 3, "duration": SHORT, "fsync": False,
          "constraint": "penalty", **kw}  # the task mode has tests of its own (test_constrained)
    return run_experiment(model, out_dir=tmp_path, **kw)


def _recorded(path) -> tuple[np.ndarray, np.ndarray]:
    run = read_run(path)
    return (np.array([e["u"] for e in run.episodes]),
            np.array([e["J_total"] for e in run.episodes]))


# --------------------------------------------------------------------------- one run per cost
@pytest.mark.parametrize("key", costs.BUILTIN)
def test_small_run_per_cost(default_model, tmp_path, key):
    res = _run(default_model, tmp_path, cost=key, iters=2, n_init=2)
    run = read_run(res.path)
    assert run.complete and len(run) == res.n_episodes == 4
    assert run.config["cost"] == key and run.config["budget"] == 4
    J = np.array([e["J_total"] for e in run.episodes])
    assert res.best_J == J.min() == res.best_so_far[-1]
    assert res.best_index == int(np.argmin(J))
    np.testing.assert_array_equal(res.best_u, run.episodes[res.best_index]["u"])
    np.testing.assert_array_equal(res.best_so_far, np.minimum.accumulate(J))
    for e in run.episodes:               # J_total = constraint + 0.01 J_opt, every term recorded
        c = e["costs"]
        assert c["J_total"] == e["J_total"]
        assert math.isclose(c["J_total"], c["constraint"] + costs.J_OPT_WEIGHT * c["J_opt"],
                            rel_tol=1e-12)
        assert not e["penalised"]
    # the recorded trajectory gives the recorded cost again
    again = costs.total(key, run.trajectory(res.best_index), res.task)
    assert again == res.best_J
    s = res.summary()
    assert list(s["best"]["u"]) == list(default_model.muscle_names)
    assert s["best"]["J_total"] == res.best_J
    json.loads(res.save_json(tmp_path / "s.json").read_text())


def test_result_fields_and_json(default_model, tmp_path):
    res = _run(default_model, tmp_path, iters=4)
    assert res.path.name.startswith("je_bo_seed0_") and res.path.suffix == ".mcap"
    assert res.U.shape == (7, default_model.n_muscles)
    assert 1 <= len(res.top) <= 5
    assert [j for _, j, _ in res.top] == sorted(j for _, j, _ in res.top)
    assert len({tuple(res.U[i]) for i, _, _ in res.top}) == len(res.top)   # distinct u
    assert res.best_traj.t[-1] == pytest.approx(SHORT)
    again = simulate(default_model, res.best_u, SHORT)   # the best trajectory at full rate
    assert res.best_traj.act.shape == again.act.shape
    assert res.best_traj.max_abs_difference(again) == 0.0
    assert res.best_measures is not None
    t = res.timings
    assert t["total"] >= t["simulate"] > 0 and t["episodes"] == 7
    data = json.loads(res.save_json(tmp_path / "x.json", extra={"outputs": {"a": "b"}})
                      .read_text())
    assert data["outputs"] == {"a": "b"} and data["n_episodes"] == 7
    assert data["best"]["endpoint_height_pct_L"] == pytest.approx(
        (res.best_traj.hand[-1, 1] - default_model.shoulder_xz[1])
        / default_model.arm_length * 100)
    again = load_result(res.path)
    assert again.best_J == res.best_J and again.best_index == res.best_index


def test_initial_design_is_one_batch_then_single_asks(default_model, tmp_path, monkeypatch):
    from arm26 import experiment

    sizes = []
    real = experiment._simulate

    def spy(model, U, duration, sim):
        sizes.append(U.shape[0])
        return real(model, U, duration, sim)

    monkeypatch.setattr(experiment, "_simulate", spy)
    res = _run(default_model, tmp_path, n_init=4, iters=3)
    assert sizes == [4, 1, 1, 1]
    groups = [e["opt"] for e in read_run(res.path).episodes]
    assert [g["group"] for g in groups] == [0, 0, 0, 0, 1, 2, 3]
    assert "points" in groups[0] and "state" in groups[0] and "state" not in groups[1]
    sizes.clear()
    rnd = _run(default_model, tmp_path, optimizer="random", n_init=2, iters=11, chunk=5)
    assert sizes == [5, 5, 3]
    # each point of an ask is simulated on its own (simulate, not simulate_batch) and records
    # its own time; together they are the run's simulation time
    timing = [e["timing"] for e in read_run(rnd.path).episodes]
    assert [t["batch"] for t in timing] == [5] * 10 + [3] * 3
    assert len({t["simulate"] for t in timing[:5]}) == 5
    assert sum(t["simulate"] for t in timing) == pytest.approx(rnd.timings["simulate"],
                                                                rel=1e-9)


def test_random_search_matches_the_optimizer(default_model, tmp_path):
    import optim

    res = _run(default_model, tmp_path, optimizer="random", seed=3, iters=5, n_init=2)
    ref = optim.RandomSearch([[0.0, 1.0]] * 6, seed=3).ask_batch(7)
    np.testing.assert_array_equal(res.U, ref)


def test_point_task_and_sim_options(default_model, tmp_path):
    task = PointToPoint(target=(0.3, 0.1))
    res = _run(default_model, tmp_path, task=task, iters=1, n_init=1, sim={"sample_dt": 0.004})
    assert read_run(res.path).config["task"] == task.to_dict()
    assert res.best_traj.sample_dt == 0.004
    assert res.best_terms["position"] == pytest.approx(
        float(np.sum((res.best_traj.hand[-1] - np.array([0.3, 0.1])) ** 2)))


# --------------------------------------------------------------------------- failures
def test_failed_episodes_get_a_finite_penalty(default_model, tmp_path, failing_simulation):
    # the first episode and the fourth fail (conftest.failing_simulation)
    res = _run(default_model, tmp_path, n_init=3, iters=3)
    eps = read_run(res.path).episodes
    told = np.array([e["J_total"] for e in eps])
    assert np.all(np.isfinite(told))
    assert [e["penalised"] for e in eps] == [True, False, False, True, False, False]
    assert told[0] == PENALTY_NO_FINITE and math.isnan(eps[0]["J_raw"])
    hi, lo = told[1:3].max(), told[1:3].min()
    assert told[3] == hi + PENALTY_MARGIN * max(hi - lo, abs(hi), 1e-6)
    assert res.best_index not in (0, 3) and res.best_J == told.min()
    assert res.summary()["n_penalised"] == 2


def test_cost_errors_are_penalised_not_raised(default_model, tmp_path):
    def broken(f):
        raise ValueError("no")

    costs.register("test_broken_cost", broken, overwrite=True)
    try:
        res = _run(default_model, tmp_path, cost="test_broken_cost", iters=1, n_init=1)
    finally:
        costs.unregister("test_broken_cost")
    eps = read_run(res.path).episodes
    assert all(e["penalised"] and "ValueError" in e["cost_error"] for e in eps)


# --------------------------------------------------------------------------- resume
@pytest.mark.parametrize("optimizer,n_init,cut", [("bo", 3, 2), ("bo", 3, 5), ("random", 2, 4)])
def test_resume_after_interrupt_equals_uninterrupted(default_model, tmp_path, optimizer,
                                                     n_init, cut):
    """Interrupt (KeyboardInterrupt from the progress callback) after ``cut`` episodes -
    inside the initial batch, after it, inside a random-search chunk - then resume."""
    # beta = 1: BO proposes a new point at every iteration (with the default 0.01 and these
    # 0.3 s episodes it repeats one point, so a wrongly restored state would pass unseen)
    kw = {"optimizer": optimizer, "n_init": n_init, "iters": 5, "seed": 7, "chunk": 3,
          "beta": 1.0}
    ref = _run(default_model, tmp_path / "ref", **kw)
    assert len({tuple(u) for u in ref.U}) == ref.n_episodes

    def stop(p: Progress) -> None:
        if p.done == cut:
            raise KeyboardInterrupt

    with pytest.raises(ExperimentInterrupted) as info:
        _run(default_model, tmp_path / "cut", progress=stop, **kw)
    path = info.value.path
    run = read_run(path)
    assert run.complete and len(run) == cut == info.value.n_episodes
    assert run.end["status"].startswith("interrupted")
    res = resume_experiment(path, fsync=False)
    assert res.n_resumed == cut and res.timings["episodes"] == ref.n_episodes - cut
    U, J = _recorded(path)
    U0, J0 = _recorded(ref.path)
    np.testing.assert_array_equal(U, U0)
    np.testing.assert_array_equal(J, J0)
    np.testing.assert_array_equal(res.best_u, ref.best_u)
    assert res.best_J == ref.best_J
    assert res.best_traj.max_abs_difference(ref.best_traj) == 0.0
    assert [i for i, _, _ in res.top] == [i for i, _, _ in ref.top]


def test_resume_with_a_larger_budget(default_model, tmp_path):
    ref = _run(default_model, tmp_path / "ref", iters=6, beta=1.0)
    assert len({tuple(u) for u in ref.U}) == ref.n_episodes       # no repeated proposal
    short = _run(default_model, tmp_path / "short", iters=2, beta=1.0)
    res = resume_experiment(short.path, iters=6, fsync=False)
    np.testing.assert_array_equal(res.J, ref.J)
    np.testing.assert_array_equal(res.U, ref.U)
    rec = read_run(short.path)
    assert rec.resumes
    # the file records the new budget; the resume record the old one
    assert (rec.config["iters"], rec.config["budget"]) == (6, ref.config["budget"])
    assert json.loads(rec.resumes[-1]["config_was"]) == {"iters": 2,
                                                         "budget": short.config["budget"]}


def test_resume_checks_the_configuration(default_model, tmp_path):
    res = _run(default_model, tmp_path, iters=1, n_init=1)
    with pytest.raises(ValueError, match="seed"):
        run_experiment(default_model, cost="je", iters=2, n_init=1, duration=SHORT, seed=1,
                       resume=res.path, fsync=False, constraint="penalty")
    with pytest.raises(ValueError, match="constraint"):  # the modes never mix
        run_experiment(default_model, cost="je", iters=2, n_init=1, duration=SHORT,
                       resume=res.path, fsync=False, constraint="task")
    again = run_experiment(default_model, cost="je", iters=3, n_init=1, duration=SHORT,
                           resume=res.path, fsync=False, constraint="penalty")
    assert again.n_episodes == 4 and again.n_resumed == 2


@pytest.fixture
def default_stop_handlers():
    """Known signal dispositions before and after a test: Python's defaults (a test elsewhere,
    or the caller, may have left others)."""
    from arm26.experiment import STOP_SIGNALS

    before = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for sig in STOP_SIGNALS:
        if sig != signal.SIGINT:
            signal.signal(sig, signal.SIG_DFL)
    yield
    for sig, handler in before.items():
        signal.signal(sig, handler)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["int", "term"])
def test_signal_stops_after_the_episode_in_flight(default_model, tmp_path, sig,
                                                  default_stop_handlers):
    """The signal arrives at a known point: from the progress hook after episode 2 (raise_signal
    runs the Python handler before it returns), so exactly 2 episodes are in the file."""
    def hook(p: Progress) -> None:
        if p.done == 2:
            signal.raise_signal(sig)
            assert signal.getsignal(sig) is not signal.SIG_DFL

    with pytest.raises(ExperimentInterrupted) as info:
        _run(default_model, tmp_path, n_init=1, iters=10, progress=hook)
    assert info.value.n_episodes == 2 and info.value.signum == sig
    run = read_run(info.value.path)
    assert run.complete and len(run) == 2
    assert run.end["status"] == f"interrupted: {signal.Signals(sig).name}"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # restored
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_second_signal_inside_a_write_waits_for_it(default_model, tmp_path,
                                                              default_stop_handlers,
                                                              monkeypatch):
    """Two SIGINTs from inside write_episode of episode 2 (index 1): the second would raise at
    once, but not inside a write; the write completes, then the run stops."""
    from arm26.recording import RunWriter

    real = RunWriter.write_episode

    def write(self, index, traj, summary):
        if index == 1:   # two Ctrl-C inside the critical write
            signal.raise_signal(signal.SIGINT)
            signal.raise_signal(signal.SIGINT)
        return real(self, index, traj, summary)

    monkeypatch.setattr(RunWriter, "write_episode", write)
    with pytest.raises(ExperimentInterrupted) as info:
        _run(default_model, tmp_path, n_init=3, iters=3)
    run = read_run(info.value.path)
    assert run.complete and len(run) == info.value.n_episodes
    assert len(run) == 2 and run.end["status"] == "interrupted: SIGINT"


# --------------------------------------------------------------------------- arguments
@pytest.mark.parametrize("kw,match", [
    ({"optimizer": "cmaes"}, "optimizer"), ({"iters": 0}, "iters"), ({"n_init": 0}, "n_init"),
    ({"beta": -1.0}, "beta"), ({"beta": math.nan}, "beta"), ({"seed": -1}, "seed"),
    ({"duration": 0.0}, "duration"), ({"cost": "nope"}, "unknown cost"),
    ({"sim": {"dt": 1}}, "simulation option"), ({"restarts": 0}, "restarts"),
])
def test_bad_arguments(default_model, tmp_path, kw, match):
    with pytest.raises(ValueError, match=match):
        _run(default_model, tmp_path, **kw)
    assert not list(tmp_path.glob("*.mcap"))


def test_progress_reports_every_episode(default_model, tmp_path):
    seen: list[Progress] = []
    res = _run(default_model, tmp_path, iters=2, n_init=2, progress=seen.append)
    assert [p.done for p in seen] == [0, 1, 2, 3, 4]
    assert all(p.total == 4 for p in seen)
    assert seen[-1].best_J == res.best_J and seen[0].last_J is None
    assert seen[-1].label == "je bo seed 0"


def test_default_stem():
    import datetime

    when = datetime.datetime(2024, 5, 6, 7, 8, 9)
    assert default_stem("je", "bo", 3, when) == "je_bo_seed3_20240506-070809"
    assert default_stem("my.mod:cost fn", "random", 0, when).startswith("my.mod-cost-fn_random")


def test_user_cost_module_function(default_model, tmp_path):
    res = _run(default_model, tmp_path, cost="arm26.costs:effort", iters=1, n_init=1)
    assert res.best_terms["J_opt"] == pytest.approx(float(np.sum(res.best_u ** 2)))


def test_bar_distance(default_model, tmp_path):
    task = PointToManifold.for_model(default_model, bar_distance=0.4)
    res = _run(default_model, tmp_path, task=task, iters=1, n_init=1)
    assert read_run(res.path).config["task"]["bar_x"] == pytest.approx(
        default_model.shoulder_xz[0] + 0.4)


# --------------------------------------------------------------------------- plots
def test_plots_return_figures(default_model, tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    from arm26 import plots

    res = _run(default_model, tmp_path, iters=3, n_init=3)
    trajs = [t for _, _, t in res.top]
    task = res.task
    figs = [plots.hand_paths(trajs, task, default_model),
            plots.hand_paths(trajs[:1], PointToPoint(target=(0.3, 0.0)), None),
            plots.speed_profiles(trajs, [str(i) for i in range(len(trajs))]),
            plots.stimulations(res.best_u, default_model.muscle_names),
            plots.best_so_far(res.best_so_far),
            plots.best_so_far({"a": res.best_so_far, "b": res.best_so_far * 2}),
            plots.best_so_far([res.best_so_far, res.best_so_far * 1.1], n_init=3)]
    for k, fig in enumerate(figs):
        assert isinstance(fig, Figure)
        out = plots.save(fig, tmp_path / f"f{k}.png")
        assert out.stat().st_size > 1000
    fig, ax = plots.new_figure()
    assert plots.stimulations(res.best_u, default_model.muscle_names, ax=ax) is fig
    # the y axis names the quantity, whatever the curves are called (a curve's name once
    # leaked into it: "best je, bo, seed 0 so far")
    for curves in (res.best_so_far, {"je, bo, seed 0": res.best_so_far},
                   [res.best_so_far, res.best_so_far * 1.1]):
        fig = plots.best_so_far(curves, label="J_opt")
        assert fig.axes[0].get_ylabel() == "best J_opt so far"
    pts = plots.posture(default_model)
    assert pts.shape == (3, 2)
    np.testing.assert_allclose(pts[0], default_model.shoulder_xz, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(pts[2] - pts[1]), default_model.forearm_length)


# --------------------------------------------------------------------------- progress display
def test_progress_display_non_tty_prints_every_ten_percent():
    from arm26.run import ProgressDisplay

    out = io.StringIO()
    d = ProgressDisplay(out, tty=False, label="je bo seed 0")
    for k in range(101):
        d.update(0, k, 100, 1.0 / (k + 1))
    d.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 10 and "100/100" in lines[-1]
    assert all("best J" in ln and "ETA" in ln for ln in lines)


def test_progress_display_tty_is_throttled_and_quiet_is_silent(monkeypatch):
    """A fake clock (1/64 s per update): with REFRESH_HZ = 10 a redraw every 7 updates
    (7/64 s >= 0.1 s > 6/64 s), i.e. at updates 0, 7, ..., 994 (143), plus the final one."""
    from arm26 import run as run_mod
    from arm26.run import REFRESH_HZ, ProgressDisplay

    assert REFRESH_HZ == 10.0
    now = [1000.0]
    monkeypatch.setattr(run_mod.time, "monotonic", lambda: now[0])
    out = io.StringIO()
    d = ProgressDisplay(out, tty=True)
    for k in range(1000):
        d.update(0, k, 1000, 0.5)
        now[0] += 1.0 / 64
    d.update(0, 1000, 1000, 0.5, final=True)
    d.close()
    text = out.getvalue()
    assert text.count("\r") == 143 + 1 and text.endswith("\n")
    assert "1000/1000" in text
    # a burst of updates at one instant draws once
    burst = io.StringIO()
    d = ProgressDisplay(burst, tty=True)
    for k in range(100):
        d.update(0, k, 100, 0.5)
    assert burst.getvalue().count("\r") == 1
    quiet = io.StringIO()
    d = ProgressDisplay(quiet, enabled=False, tty=True)
    d.update(0, 1, 2, 0.5)
    d.close()
    assert quiet.getvalue() == ""


def test_no_warnings_leak(default_model, tmp_path):
    """A run neither raises nor leaks a warning, and records none (the default model and
    settings give no GP jitter, no RuntimeWarning)."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        res = _run(default_model, tmp_path, iters=2, n_init=2)
        again = load_result(res.path)
    assert [str(w.message) for w in seen] == []
    assert res.warnings == [] and res.summary()["warnings"] == []
    assert again.best_J == res.best_J


def test_warnings_inside_a_run_are_recorded_not_leaked(default_model, tmp_path, monkeypatch):
    from arm26 import experiment

    real = experiment._simulate

    def noisy(model, U, duration, sim):
        warnings.warn("test warning from the simulation", RuntimeWarning, stacklevel=1)
        return real(model, U, duration, sim)

    monkeypatch.setattr(experiment, "_simulate", noisy)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        res = _run(default_model, tmp_path, iters=1, n_init=1)
    assert not [w for w in seen if "test warning" in str(w.message)]
    assert res.warnings == ["RuntimeWarning: test warning from the simulation"]


def test_ard_is_recorded_and_used(default_model, tmp_path):
    """ARD: the default, recorded only when on (the paper's isotropic configuration is recorded
    as it was), honoured by the optimiser and on resume, and it changes the proposals once the
    GP is fitted."""
    plain = _run(default_model, tmp_path / "plain", iters=3, beta=1.0, ard=False)
    assert "ard" not in plain.config["optimizer_settings"]
    ard = _run(default_model, tmp_path / "ard", iters=3, beta=1.0)
    assert ard.config["optimizer_settings"]["ard"] is True
    np.testing.assert_array_equal(ard.U[:3], plain.U[:3])  # the same initial design
    assert not np.array_equal(ard.U[3:], plain.U[3:])
    short = _run(default_model, tmp_path / "short", iters=1, beta=1.0, ard=True)
    res = resume_experiment(short.path, iters=3, fsync=False)
    np.testing.assert_array_equal(res.U, ard.U)
    with pytest.raises(ValueError, match="ard"):
        _run(default_model, tmp_path / "bad", ard="yes")
