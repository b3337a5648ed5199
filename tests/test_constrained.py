"""The task mode of a run (the default): the rest posture fulfils the task, J is J_opt."""

from __future__ import annotations

import math
import signal

import numpy as np
import pytest

from arm26.experiment import ExperimentInterrupted, Progress, resume_experiment, run_experiment
from arm26.recording import read_run
from arm26.rest import rest_postures
from arm26.run import main
from arm26.tasks import PointToManifold, PointToPoint

SIM = {"time_cap": 3.0}


def _run(model, tmp_path, **kw):
    kw = {"cost": "je", "iters": 4, "n_init": 3, "fsync": False, "sim": SIM, "pool": 24, **kw}
    return run_experiment(model, out_dir=tmp_path, **kw)


def _episodes(path):
    return read_run(path).episodes


@pytest.fixture(scope="module")
def task_run(default_model, tmp_path_factory):
    return _run(default_model, tmp_path_factory.mktemp("task"))


def test_every_asked_stimulation_rests_on_the_bar(task_run, default_model):
    eps = _episodes(task_run.path)
    cfg = read_run(task_run.path).config
    assert cfg["constraint"]["mode"] == "task" and cfg["constraint"]["tol"] == 0.005
    U = np.array([e["u"] for e in eps])
    R = rest_postures(default_model, U)
    bar = task_run.task.bar_x
    assert R.ok.all()
    assert np.abs(R.hand[:, 0] - bar).max() <= 0.005 + 1e-9
    for e, x in zip(eps, R.hand[:, 0], strict=True):
        assert e["feasible"] and e["rest_x"] == pytest.approx(x, abs=1e-9)


def test_objective_is_j_opt_told_as_its_log(task_run):
    eps = _episodes(task_run.path)
    n_missed = 0
    for e in eps:
        assert e["rest_gap"] >= 0.0 and math.isfinite(e["miss"])
        if e["penalised"]:
            n_missed += e["missed"]
            assert "y" not in e
            continue
        assert e["J_total"] == e["J_opt"]
        assert e["y"] == math.log(e["J_opt"])
        assert e["J_eq7"] == pytest.approx(e["costs"]["constraint"] + 0.01 * e["J_opt"])
        # not missed: the movement ended within tol of the rest posture the constraint checked
        assert e["rest_gap"] <= 0.005 and abs(e["miss"]) <= 0.01
    s = task_run.summary()
    assert s["n_missed"] == n_missed == int(task_run.missed.sum())
    gaps = [e["rest_gap"] for e in eps]
    assert s["rest_gap"]["max"] == max(gaps) and s["rest_gap"]["median"] == np.median(gaps)
    assert s["best"]["rest_gap"] == eps[task_run.best_index]["rest_gap"]
    assert not task_run.penalised[task_run.best_index]


def test_polish_ftol_recorded_only_when_not_the_old_default(default_model, tmp_path,
                                                           task_run):
    """The SLSQP ftol of the constrained polish: runs with 1e-9 (every run before the option)
    keep their configuration; another value is recorded and a resume keeps using it."""
    assert "polish_ftol" not in task_run.config["optimizer_settings"]
    loose = _run(default_model, tmp_path / "loose", iters=2, polish_ftol=1e-4)
    assert loose.config["optimizer_settings"]["polish_ftol"] == 1e-4
    short = _run(default_model, tmp_path / "short", iters=1, polish_ftol=1e-4)
    again = resume_experiment(short.path, iters=2, fsync=False)
    np.testing.assert_array_equal(again.U, loose.U)


def test_resume_gives_the_same_run(default_model, tmp_path, task_run):
    def ctrl_c(p: Progress) -> None:
        if p.done == 4:
            signal.raise_signal(signal.SIGINT)

    with pytest.raises(ExperimentInterrupted) as info:
        _run(default_model, tmp_path, progress=ctrl_c)
    again = run_experiment(default_model, resume=info.value.path, cost="je", iters=4, n_init=3,
                           fsync=False, sim=SIM, pool=24)
    assert again.n_resumed == 4
    ref = _episodes(task_run.path)
    got = _episodes(again.path)
    assert [e["u"] for e in got] == [e["u"] for e in ref]
    assert [e["J_total"] for e in got] == [e["J_total"] for e in ref]


def test_random_testing_samples_the_same_feasible_set(default_model, tmp_path):
    res = _run(default_model, tmp_path, optimizer="random", iters=2, n_init=1)
    R = rest_postures(default_model, res.U)
    assert R.ok.all() and np.abs(R.hand[:, 0] - res.task.bar_x).max() <= 0.005 + 1e-9


def test_penalty_mode_keeps_eq7(default_model, tmp_path):
    res = _run(default_model, tmp_path, constraint="penalty", iters=1, n_init=2, duration=0.2)
    for e in _episodes(res.path):
        c = e["costs"]
        assert e["J_total"] == c["J_total"] == pytest.approx(c["constraint"] + 0.01 * c["J_opt"])
        assert "rest_gap" in e and "feasible" not in e


def test_unreachable_target_names_the_reachable_range(default_model, tmp_path):
    task = PointToPoint(target=(2.0, 0.0))
    with pytest.raises(ValueError, match=r"no stimulation .* brings the hand to rest at "
                                         r"\(2\.0000, 0\.0000\).*comes to rest at x in"):
        _run(default_model, tmp_path, task=task)


@pytest.mark.parametrize("kw, match", [({"tol": 0.0}, "tol must be a positive"),
                                       ({"tol": float("nan")}, "tol must be a positive"),
                                       ({"constraint": "bar"}, "constraint must be one of"),
                                       ({"polish_ftol": 0.0}, "polish_ftol must be")])
def test_bad_constraint_arguments(default_model, tmp_path, kw, match):
    with pytest.raises(ValueError, match=match):
        _run(default_model, tmp_path, **kw)


@pytest.mark.parametrize("argv, match", [
    (["--tol", "0"], "--tol must be a positive"),
    (["--weight", "0.1"], "--weight applies to --constraint penalty only"),
    (["--constraint", "penalty", "--tol", "0.01"], "--tol applies to --constraint task only")])
def test_cli_refuses_mixed_options(argv, match, capsys):
    assert main(argv + ["--iters", "1", "--quiet"]) == 2
    assert match in capsys.readouterr().err


def test_cli_help_tells_the_modes_apart(capsys):
    try:
        assert main(["--help"]) == 0
    except SystemExit as exc:  # argparse's own exit
        assert exc.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "--constraint {task,penalty}" in out and "eq. 7 literally" in out


def test_bar_task_for_a_swapped_model(setA_model, tmp_path):
    task = PointToManifold.for_model(setA_model)
    res = _run(setA_model, tmp_path, task=task, iters=1, n_init=2)
    R = rest_postures(setA_model, res.U)
    assert R.ok.all() and np.abs(R.hand[:, 0] - task.bar_x).max() <= 0.005 + 1e-9


# -- the study in the task mode --------------------------------------------------------------


def test_study_settings_and_captions_per_mode():
    from arm26 import study

    with pytest.raises(ValueError, match="weight applies to the penalty mode"):
        study.Settings(weight=0.001)
    with pytest.raises(ValueError, match="tol must be a positive"):
        study.Settings(tol=0.0)
    with pytest.raises(ValueError, match="constraint must be"):
        study.Settings(constraint="bar")
    task = study.captions(study.Settings())
    assert "J_opt of every evaluation that fulfilled the task" in task["fig6_random_vs_bo.png"]
    assert "best J_opt so far" in task["fig7_convergence.png"]
    pen = study.captions(study.Settings(constraint="penalty"))
    assert "J_total of every evaluation" in pen["fig6_random_vs_bo.png"]


@pytest.mark.slow
def test_tiny_task_mode_study(tmp_path):
    """The study in the task mode end to end: every best movement rests on the bar."""
    import json

    from arm26.paper import main as paper

    out = tmp_path / "study"
    assert paper(["--out", str(out), "--iters", "3", "--init", "2", "--repeats", "2",
                  "--compare", "2", "--time-cap", "3", "--quiet", "--jobs", "2"]) == 0
    manifest = json.loads((out / "study.json").read_text())
    assert manifest["settings"]["constraint"] == "task"
    for row in manifest["tableS1"]:
        assert row["miss"] is not None and row["miss"] <= 0.01


def test_task_run_messages_validate_against_their_schemas(task_run):
    """A real task-mode run file: every JSON message (the episode summaries with the rest
    posture fields, the run with the constraint config) validates against its channel's
    schema, with mcap's own reader."""
    import json

    import jsonschema
    from mcap.reader import make_reader

    seen = set()
    with open(task_run.path, "rb") as f:
        validators = {}
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            if channel.message_encoding != "json":
                continue
            if schema.id not in validators:
                validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            validators[schema.id].validate(json.loads(message.data))
            seen.add(channel.topic)
    assert {"/arm26/episode", "/arm26/run"} <= seen


def test_resume_refuses_a_file_without_a_constraint_mode(default_model, tmp_path, task_run):
    """A run file whose configuration does not say which mode made it is not resumed."""
    from arm26.experiment import resume_experiment
    from arm26.recording import RunWriter

    config = dict(read_run(task_run.path).config)
    del config["constraint"]
    path = tmp_path / "old.mcap"
    traj = task_run.best_traj
    with RunWriter(path, config, default_model, fsync=False) as w:
        w.write_episode(0, traj, {"u": [float(x) for x in traj.u], "J_total": 1.0})
    with pytest.raises(ValueError, match="does not say which constraint mode made it"):
        resume_experiment(path)


def test_bench_bo_times_the_arms_constrained_ask(task_run, capsys):
    """`bench bo --arm RUN`: the recorded optimiser rebuilt after n episodes (as a resume does)
    and asked again, timed against the unconstrained ask; too few episodes are refused."""
    from arm26.bench import main as bench
    from arm26.bench_bo import _time_arm

    assert bench(["bo", "--arm", str(task_run.path), "--n", "5", "--iters", "1"]) == 0
    out = capsys.readouterr().out
    assert "constrained   CPU" in out and "unconstrained CPU" in out
    cpu, wall, base = _time_arm(str(task_run.path), 5, 2)
    assert len(cpu) == len(wall) == len(base) == 2 and min(cpu + wall + base) > 0
    eps = _episodes(task_run.path)
    with pytest.raises(ValueError, match="fewer than"):
        _time_arm(str(task_run.path), len(eps) + 1, 1)


def test_told_pool_rows_are_replaced_deterministically(default_model):
    """TaskConstraint.add_told: a pool row the optimiser was told is replaced by a fresh
    feasible sample, so the sampler never offers a point already run; the same told sequence
    gives the same pool (a resumed run's)."""
    from arm26.feasible import TaskConstraint, feasible_set

    fs = feasible_set(default_model, PointToManifold.for_model(default_model), 0.005)
    a, b = TaskConstraint(fs, seed=3, pool_size=6), TaskConstraint(fs, seed=3, pool_size=6)
    first = a.pool.copy()
    a.add_told(first[[1, 4]])
    for row in first[[1, 4]]:
        assert not np.all(a.pool == row, axis=1).any()
    np.testing.assert_array_equal(a.pool[[0, 2, 3, 5]], first[[0, 2, 3, 5]])
    assert fs.feasible(a.pool).all() and a.exact(a.pool).all()
    b.add_told(first[1]), b.add_told(first[4])   # one at a time, as a run tells them
    np.testing.assert_array_equal(a.pool, b.pool)
    rng = np.random.default_rng(0)
    drawn = a.sample(rng, 6)
    assert not any(np.all(drawn == r, axis=1).any() for r in first[[1, 4]])
