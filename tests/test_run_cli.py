"""``python -m arm26.run`` end to end: files written, resume, Ctrl-C, a second geometry, bad
arguments. Small budgets and a fixed 0.3 s duration keep the runs short; the full default run
(10 + 600 episodes, free duration) is marked slow."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from arm26 import costs
from arm26.recording import read_run
from arm26.run import main

SMALL = ["--duration", "0.3", "--constraint", "penalty"]  # the task mode: test_constrained
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _cli(args: list[str], cwd: Path, **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run([sys.executable, "-m", "arm26.run", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=600, **kw)


def _runs(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.mcap"))


def _sequence(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = read_run(path)
    return (np.array([e["u"] for e in run.episodes]),
            np.array([e["J_total"] for e in run.episodes]))


def _check_outputs(summary_path: Path) -> dict:
    """The JSON, its figures and its MCAP agree; returns the JSON."""
    s = json.loads(summary_path.read_text())
    out = s["outputs"]
    assert set(out) == {"mcap", "json", "paths", "speed", "stimulation", "best_so_far"}
    for k in ("paths", "speed", "stimulation", "best_so_far"):
        png = Path(out[k])
        assert png.name == summary_path.stem + f"_{k}.png"
        assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 5000
    run = read_run(out["mcap"], validate=True)
    assert run.complete and len(run) == s["n_episodes"]
    J = [e["J_total"] for e in run.episodes]
    assert s["best"]["J_total"] == min(J)                      # best reported = min recorded
    assert s["best"]["index"] == run.best()
    best_u = run.episodes[s["best"]["index"]]["u"]
    assert list(s["best"]["u"].values()) == best_u
    assert list(s["best"]["u"]) == list(run.model().muscle_names)
    assert s["best_so_far"] == list(np.minimum.accumulate(J))
    return s


# --------------------------------------------------------------------------- every cost key
def test_cli_defaults_are_the_experiments():
    """run.DEFAULTS repeats the experiment's defaults as literals (a light --help): equal."""
    from arm26 import experiment
    from arm26.run import DEFAULTS

    assert DEFAULTS["beta"] == experiment.DEFAULT_BETA
    assert DEFAULTS["min_distance"] == experiment.DEFAULT_MIN_DISTANCE
    assert DEFAULTS["tol"] == experiment.DEFAULT_TOL
    assert DEFAULTS["ard"] == experiment.DEFAULT_ARD


def test_all_costs_small_budget_in_parallel(tmp_path):
    r = _cli(["--cost", "all", "--iters", "2", "--init", "2", "--jobs", "2", *SMALL,
              "--out", "out"], tmp_path)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    runs = _runs(out)
    assert len(runs) == len(costs.BUILTIN) == 9
    for key in costs.BUILTIN:
        [mcap] = [p for p in runs if p.name.startswith(f"{key}_bo_seed0_")]
        s = _check_outputs(mcap.with_suffix(".json"))
        assert s["config"]["cost"] == key and s["n_episodes"] == 4
        assert mcap.name in r.stdout
    table = r.stdout.split("best stimulation per run")[1]
    for name in ("SAV", "SRV", "MEF", "MEE", "BEF", "BEE", "J_total", "J_opt", "height[%L]",
                 "v_peak[m/s]", "settle[s]"):
        assert name in table
    rows = [ln for ln in table.splitlines() if ln.split()[:2] and ln.split()[1:2] == ["bo"]]
    assert [ln.split()[0] for ln in rows] == list(costs.BUILTIN)
    # stderr is not a terminal here: a progress line every ~10 %
    lines = [ln for ln in r.stderr.splitlines() if "best J" in ln]
    assert 5 <= len(lines) <= 40 and "36/36" in lines[-1]


def test_single_run_outputs_and_quiet(tmp_path):
    r = _cli(["--iters", "2", "--init", "2", *SMALL, "--quiet"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    [mcap] = _runs(tmp_path / "recordings")                   # the default --out
    assert mcap.name.startswith("je_bo_seed0_")
    s = _check_outputs(mcap.with_suffix(".json"))
    assert s["config"]["optimizer_settings"] == {"seed": 0, "beta": 1.0, "n_init": 2,
                                                 "restarts": 30, "batch_size": 1,
                                                 "ard": True, "min_distance": 0.01}
    for k, p in s["outputs"].items():
        assert p in r.stdout, k


# --------------------------------------------------------------------------- second geometry
def test_second_geometry_through_model(tmp_path, model_path_setA, setA_model):
    r = _cli(["--model", str(model_path_setA), "--optimizer", "random", "--iters", "3",
              "--init", "2", "--cost", "jee", *SMALL, "--out", "."], tmp_path)
    assert r.returncode == 0, r.stderr
    [mcap] = _runs(tmp_path)
    assert mcap.name.startswith("jee_random_seed0_")
    s = _check_outputs(mcap.with_suffix(".json"))
    run = read_run(mcap)
    assert run.model_sha256 == setA_model.sha256
    assert run.model().arm_length == pytest.approx(0.309 + 0.333)
    assert run.config["task"]["bar_x"] == pytest.approx(
        setA_model.shoulder_xz[0] + 0.85 * setA_model.arm_length)
    assert s["model"]["arm_length"] == pytest.approx(setA_model.arm_length)


def test_point_task(tmp_path):
    r = _cli(["--task", "point", "--target", "0.3", "0.1", "--iters", "1", "--init", "1",
              *SMALL, "--quiet", "--out", "."], tmp_path)
    assert r.returncode == 0, r.stderr
    [mcap] = _runs(tmp_path)
    assert read_run(mcap).config["task"]["target"] == [0.3, 0.1]


# --------------------------------------------------------------------------- resume
@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """An uninterrupted run: 3 initial + 30 iterations (the resume tests' reference)."""
    from arm26 import load_model
    from arm26.experiment import run_experiment

    out = tmp_path_factory.mktemp("reference")
    res = run_experiment(load_model(), cost="je", iters=30, n_init=3, duration=0.3,
                         out_dir=out, fsync=False, constraint="penalty")
    return _sequence(res.path)


def test_resume_with_larger_budget_through_the_command_line(tmp_path, reference_run):
    r = _cli(["--iters", "4", "--init", "3", *SMALL, "--quiet", "--out", "."], tmp_path)
    assert r.returncode == 0, r.stderr
    [mcap] = _runs(tmp_path)
    r = _cli(["--resume", str(mcap), "--iters", "30", "--quiet"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert _runs(tmp_path) == [mcap]                         # continued in place
    U, J = _sequence(mcap)
    np.testing.assert_array_equal(U, reference_run[0])
    np.testing.assert_array_equal(J, reference_run[1])
    s = _check_outputs(mcap.with_suffix(".json"))
    assert s["n_resumed"] == 7 and s["n_episodes"] == 33
    assert s["best"]["J_total"] == reference_run[1].min()
    np.testing.assert_array_equal(list(s["best"]["u"].values()),
                                  reference_run[0][np.argmin(reference_run[1])])


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL],
                         ids=["ctrl-c", "term", "kill"])
def test_interrupt_then_resume_equals_uninterrupted(tmp_path, reference_run, sig):
    """The signal arrives at a known point: the process sends it to itself right after its 4th
    episode is written (tests/_faultkit.py), not after a sleep racing the simulation."""
    from _faultkit import run_cli

    proc = run_cli("arm26.run", ["--iters", "1000", "--init", "3", *SMALL, "--out", "."],
                   tmp_path, signal_after=(4, sig))
    [mcap] = _runs(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = read_run(mcap)
    done = len(run)
    assert done == 4                       # exactly the episodes written before the signal
    err = proc.stderr
    if sig != signal.SIGKILL:              # clean stop: closed file, exit 128 + signal
        assert proc.returncode == 128 + sig, err
        assert f"python -m arm26.run --resume {mcap}" in err
        assert run.complete and run.end["status"] == f"interrupted: {signal.Signals(sig).name}"
    else:
        assert proc.returncode == -signal.SIGKILL
    r = _cli(["--resume", str(mcap), "--iters", "30", "--quiet"], tmp_path)
    assert r.returncode == 0, r.stderr
    U, J = _sequence(mcap)
    np.testing.assert_array_equal(U, reference_run[0])
    np.testing.assert_array_equal(J, reference_run[1])
    assert _check_outputs(mcap.with_suffix(".json"))["n_resumed"] == done


# --------------------------------------------------------------------------- bad arguments
@pytest.mark.parametrize("argv,message", [
    (["--iters", "0"], "--iters must be >= 1"),
    (["--init", "0"], "--init must be >= 1"),
    (["--beta", "-0.5"], "--beta"),
    (["--beta", "nan"], "--beta"),
    (["--min-distance", "-0.1"], "--min-distance"),
    (["--restarts", "0"], "--restarts"),
    (["--seed", "-1"], "--seed"),
    (["--jobs", "0"], "--jobs"),
    (["--iters", "ten"], "invalid int value"),
    (["--duration", "soon"], "--duration"),
    (["--duration", "-1"], "--duration"),
    (["--cost", "nope"], "unknown cost"),
    (["--cost", "nomodule_xyz:f"], "cannot import"),
    (["--optimizer", "cmaes"], "invalid choice"),
    (["--task", "point"], "--target"),
    (["--target", "0.3", "0.1"], "--task point only"),
    (["--bar-distance", "-0.1"], "--bar-distance"),
    (["--weight", "-1"], "--weight"),
    (["--model", "missing.xml"], "file not found"),
    (["--resume", "missing.mcap"], "file not found"),
    (["--unknown"], "unrecognized arguments"),
    (["--live", "--jobs", "2"], "--live streams the runs of this process"),
])
def test_bad_arguments_exit_2(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "usage:" in err and message in err
    assert not list(tmp_path.rglob("*.mcap"))


def test_bad_files_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    junk = tmp_path / "junk.xml"
    junk.write_text("not xml at all")
    assert main(["--model", str(junk)]) == 2
    assert "--model" in capsys.readouterr().err
    assert main(["--resume", str(junk)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_weight_sets_the_trade_off(tmp_path, monkeypatch):
    """--weight W: every recorded J_total is constraint + W * J_opt, and it is recorded."""
    monkeypatch.chdir(tmp_path)
    assert main(["--iters", "1", "--init", "2", *SMALL, "--weight", "0.5", "--quiet",
                 "--out", "."]) == 0
    [mcap] = _runs(tmp_path)
    run = read_run(mcap)
    assert run.config["cost_options"] == {"weight": 0.5}
    for ep in run.episodes:
        c = ep["costs"]
        assert ep["J_total"] == pytest.approx(c["constraint"] + 0.5 * c["J_opt"], rel=1e-12)
    assert main(["--resume", str(mcap), "--weight", "0.01"]) == 2


def test_resume_refuses_different_settings(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["--iters", "1", "--init", "1", *SMALL, "--quiet", "--out", "."]) == 0
    [mcap] = _runs(tmp_path)
    capsys.readouterr()
    assert main(["--resume", str(mcap), "--seed", "4"]) == 2
    assert "--seed 4 differs from the recorded run" in capsys.readouterr().err
    assert main(["--resume", str(mcap), "--duration", "1"]) == 2
    assert "taken from the run file" in capsys.readouterr().err
    assert main(["--resume", str(mcap), "--seed", "0", "--iters", "1", "--quiet"]) == 0


def test_exit_codes_from_a_shell(tmp_path):
    r = _cli(["--iters", "-3"], tmp_path)
    assert r.returncode == 2 and "usage: python -m arm26.run" in r.stderr
    r = _cli(["--help"], tmp_path)
    assert r.returncode == 0 and "--resume FILE" in r.stdout


# --------------------------------------------------------------------------- full budget
@pytest.mark.slow
def test_full_default_run(tmp_path):
    """The paper's defaults: --cost je, BO, 10 + 600 episodes, free duration."""
    t0 = time.monotonic()
    r = _cli(["--cost", "je", "--out", "."], tmp_path)
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stderr
    [mcap] = _runs(tmp_path)
    s = _check_outputs(mcap.with_suffix(".json"))
    assert s["n_episodes"] == 610
    assert s["config"]["optimizer_settings"] == {"seed": 0, "beta": 1.0, "n_init": 10,
                                                 "restarts": 30, "batch_size": 1,
                                                 "min_distance": 0.01, "ard": True}
    assert s["config"]["duration"] is None
    assert s["config"]["sim"] == {"rtol": 1e-7, "timestep": 0.02}
    print(f"full default run: {wall:.1f} s wall; timings {s['timings']}")
