"""The study command (arm26.study, python -m arm26.paper): the plan of runs, a tiny study end to
end (every figure and table from real runs), idempotence, sharding gives the same files as one
machine, continuing partial runs, refusing a directory made with other settings, recorded
movements in Table S1."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from arm26 import study
from arm26.paper import main
from arm26.recording import read_run
from arm26.study import Settings, plan, run_path

#: A tiny study: 2 + 2 episodes per run, movements capped at 0.3 s.
#: (penalty mode: 0.3 s movements never arrive at their rest posture; the task mode's study is
#: tested in test_constrained.py)
TINY = ["--iters", "2", "--init", "2", "--repeats", "2", "--compare", "2", "--time-cap", "0.3",
        "--fixed-duration", "0.3", "--quiet", "--constraint", "penalty"]
TINY_SETTINGS = Settings(iters=2, n_init=2, repeats=2, compare=2, time_cap=0.3,
                         fixed_duration=0.3, constraint="penalty")


def test_plan_of_the_paper():
    runs = plan(Settings())
    ids = [r.id for r in runs]
    assert len(ids) == len(set(ids)) == 9 + 1 + 29 + 3 + 9       # 51 files
    by = {r.id: r for r in runs}
    assert sum("fig7" in r.used_by for r in runs) == 30
    assert sum("fig6" in r.used_by for r in runs) == 6
    assert {r.optimizer for r in runs if "fig6" in r.used_by} == {"bo", "random"}
    assert sum("figS1" in r.used_by for r in runs) == 9
    assert all(r.task == "point" for r in runs if "figS1" in r.used_by)
    je = by["manifold_je_bo_seed0"]
    assert set(je.used_by) == {"fig3", "tableS1", "fig4", "fig6", "fig7"}
    assert by["manifold_je_bo_seed0_T1"].duration == 1.0
    assert by["manifold_jee_bo_seed0"].used_by[0] == "fig5"
    # the shards partition the plan
    parts = [study.shard(runs, i, 4) for i in range(4)]
    assert sorted(r.id for p in parts for r in p) == sorted(ids)
    with pytest.raises(ValueError, match="shard"):
        study.shard(runs, 4, 4)
    with pytest.raises(ValueError, match="compare"):
        Settings(compare=1)
    with pytest.raises(ValueError, match="time_cap"):
        Settings(time_cap=-1.0)
    with pytest.raises(ValueError, match="ard"):
        Settings(ard="yes")


def test_point_target_on_the_bar_line():
    model = study.load_study_model(Settings())
    run = next(r for r in plan(Settings(point_height=10.0)) if r.task == "point")
    task = study.task_of(run, Settings(point_height=10.0), model)
    bar = study.task_of(plan(Settings())[0], Settings(), model)
    assert task.target[0] == pytest.approx(bar.bar_x)
    assert task.target[1] == pytest.approx(model.shoulder_xz[1] + 0.1 * model.arm_length)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    assert main(["--out", str(out), *TINY]) == 0
    return out


def test_tiny_study_end_to_end(tiny_study, capsys):
    out = tiny_study
    runs = plan(TINY_SETTINGS)
    assert len(runs) == 9 + 1 + 1 + 2 + 9
    for r in runs:
        rec = read_run(run_path(out, r))
        assert rec.complete and len(rec.episodes) == 4
        assert rec.config["cost"] == r.cost and rec.config["seed"] == r.seed
    for name in study.FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    manifest = json.loads((out / "study.json").read_text())
    assert manifest["settings"]["iters"] == 2
    assert len(manifest["runs"]) == len(runs)
    s6 = manifest["fig6"]
    assert 0.0 <= s6["p"] <= 1.0 and s6["n_bo"] == s6["n_random"] == 8
    assert s6["significant"] == (s6["p"] < 0.01)
    # Fig. 7's statistics are the best-so-far ends of the je BO runs
    finals = [min(e["J_total"] for e in read_run(run_path(out, r)).episodes)
              for r in runs if "fig7" in r.used_by]
    assert manifest["fig7"]["final_mean"] == pytest.approx(np.mean(finals), rel=1e-12)
    with open(out / "tableS1.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["cost"] for r in rows] == list(study.ALL_COSTS)
    best = {r.cost: min(e["J_total"] for e in read_run(run_path(out, r)).episodes)
            for r in runs if r.task == "manifold" and r.seed == 0 and r.optimizer == "bo"
            and r.duration is None}
    for r in rows:
        assert float(r["J_total"]) == pytest.approx(best[r["cost"]], rel=1e-12)
        assert math.isfinite(float(r["endpoint_height"]))
    report = (out / "report.md").read_text()
    for name in study.FIGURES:
        assert f"]({name})" in report
    assert "Table S1" in report and "p = " in report and "?" not in report.split("\n")[2]
    assert study.provenance(manifest["environment"]) in report.split("\n")[2]
    assert "| manifold_je_bo_seed0 |" in report.split("## Best stimulation")[1]
    je = next(r for r in manifest["runs"] if r["id"] == "manifold_je_bo_seed0")
    rec = read_run(run_path(out, plan(TINY_SETTINGS)[7]))
    assert list(je["best_u"].values()) == rec.episodes[je["best_index"]]["u"]


def test_report_provenance_inside_and_outside_a_git_checkout():
    """pip install . from an sdist has no git checkout: the report says so, with no '?'."""
    env = {"arm26_version": "0.1.0", "mujoco_version": "4.1.0", "python_version": "3.11.7"}
    outside = study.provenance(env)
    assert outside == ("arm26 0.1.0 (not from a git checkout), MuJoCo 4.1.0, Python 3.11.7")
    inside = study.provenance({**env, "git_commit": "0123456789abcdef", "git_dirty": "true"})
    assert "(git 0123456789, with local changes)" in inside
    assert "?" not in outside + inside + study.provenance({})


def test_rerun_is_a_no_op_and_list(tiny_study, capsys):
    out = tiny_study
    mtimes = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*.mcap")}
    assert main(["--out", str(out), *TINY]) == 0
    assert "all 22 runs are done" in capsys.readouterr().err
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*.mcap")} == mtimes
    assert main(["--out", str(out), *TINY, "--list"]) == 0
    text = capsys.readouterr().out
    assert "22 done, 0 partial, 0 missing" in text and "manifold_je_random_seed1" in text


def test_shards_make_the_same_files(tiny_study, tmp_path, capsys):
    out = tmp_path / "sharded"
    assert main(["--out", str(out), *TINY, "--shard", "0/2"]) == 0
    assert main(["--out", str(out), *TINY, "--report-only"]) == 1      # half the runs missing
    assert "11 of 22 runs are not finished" in capsys.readouterr().err
    assert main(["--out", str(out), *TINY, "--shard", "1/2"]) == 0
    assert not (out / "report.md").exists()
    assert main(["--out", str(out), *TINY, "--report-only"]) == 0
    for r in plan(TINY_SETTINGS):
        a = read_run(run_path(tiny_study, r)).episodes
        b = read_run(run_path(out, r)).episodes
        assert [e["u"] for e in a] == [e["u"] for e in b]                  # bit for bit
        assert [e["J_total"] for e in a] == [e["J_total"] for e in b]
    assert json.loads((out / "study.json").read_text())["fig6"]["p"] == \
        json.loads((tiny_study / "study.json").read_text())["fig6"]["p"]


def test_partial_runs_continue_and_other_settings_are_refused(tiny_study, tmp_path, capsys):
    out = tmp_path / "grow"
    # a study with 1 iteration, then the same with 2: every run continues to 2 + 2 episodes
    small = [a if a != "2" or TINY[i - 1] != "--iters" else "1" for i, a in enumerate(TINY)]
    assert main(["--out", str(out), *small, "--shard", "0/11"]) == 0       # 2 runs
    first = plan(TINY_SETTINGS)[0]
    assert len(read_run(run_path(out, first)).episodes) == 3
    assert main(["--out", str(out), *TINY, "--list"]) == 0
    assert "0 done, 2 partial, 20 missing" in capsys.readouterr().out
    assert main(["--out", str(out), *TINY, "--shard", "0/11"]) == 0
    grown = read_run(run_path(out, first)).episodes
    whole = read_run(run_path(tiny_study, first)).episodes
    assert [(e["u"], e["J_total"]) for e in grown] == [(e["u"], e["J_total"]) for e in whole]
    # another seed-defining setting: refused, the file untouched
    before = run_path(out, first).read_bytes()
    assert main(["--out", str(out), *TINY, "--init", "3", "--shard", "0/11"]) == 2
    err = capsys.readouterr().err
    assert "other settings" in err and "n_init" in err
    # the kernel is one too: the runs were made with ARD (the default), --no-ard is refused
    assert main(["--out", str(out), *TINY, "--no-ard", "--shard", "0/11"]) == 2
    assert "other settings" in capsys.readouterr().err
    assert run_path(out, first).read_bytes() == before


def test_recorded_movements_give_errors(tiny_study, tmp_path):
    # two "recorded" trials: minimum-jerk reaches to the bar at two heights
    model = study.load_study_model(TINY_SETTINGS)
    x0 = np.array([0.26, -0.335])
    lines = ["trial,t,x,z"]
    for k, z_end in enumerate((-0.10, -0.05)):
        t = np.linspace(0.0, 0.8, 161)
        s = 10 * (t / 0.8) ** 3 - 15 * (t / 0.8) ** 4 + 6 * (t / 0.8) ** 5
        end = np.array([study.task_of(plan(TINY_SETTINGS)[0], TINY_SETTINGS, model).bar_x,
                        z_end])
        for ti, si in zip(t, s, strict=True):
            p = x0 + si * (end - x0)
            lines.append(f"s{k},{ti:.4f},{p[0]:.6f},{p[1]:.6f}")
    csv_path = tmp_path / "trials.csv"
    csv_path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "with_data"
    (out / "runs").mkdir(parents=True)
    for r in plan(TINY_SETTINGS):                     # reuse the tiny study's finished runs
        run_path(out, r).write_bytes(run_path(tiny_study, r).read_bytes())
    assert main(["--out", str(out), *TINY, "--human", str(csv_path)]) == 0
    with open(out / "tableS1.csv") as f:
        rows = list(csv.DictReader(f))
    # the reference endpoint height: the mean of the trials' ends (shoulder at the origin),
    # in % of L (the movement ends at the 5 % speed threshold, a little before the end)
    ref = np.mean([-0.10, -0.05]) / model.arm_length * 100
    for r in rows:
        expect = float(r["endpoint_height"]) - ref
        assert float(r["endpoint_height_error"]) == pytest.approx(expect, abs=0.5)
    assert "Errors against the recorded movements" in (out / "report.md").read_text()


@pytest.mark.parametrize("argv", [["--shard", "2/2"], ["--shard", "x"], ["--jobs", "0"],
                                  ["--compare", "1"], ["--report-only", "--list"],
                                  ["--model", "/nonexistent.xml"], ["--human", "/nope.csv"]])
def test_bad_arguments(argv, tmp_path, capsys):
    assert main(["--out", str(tmp_path), *argv]) == 2
    assert capsys.readouterr().err.strip()


def test_interrupted_study_continues(tmp_path):
    """Ctrl-C in the middle of a run (sent by the process to itself right after its 10th
    episode is written, tests/_faultkit.py): exit 130, the file readable and partial; the same
    command again finishes it with the episodes of an uninterrupted run."""
    import signal

    from _faultkit import run_cli, sequence

    args = ["--iters", "60", "--init", "2", "--repeats", "2", "--compare", "2", "--time-cap",
            "0.3", "--fixed-duration", "0.3", "--quiet", "--shard", "0/22",
            "--constraint", "penalty"]
    settings = Settings(iters=60, n_init=2, repeats=2, compare=2, time_cap=0.3,
                        fixed_duration=0.3, constraint="penalty")
    first = plan(settings)[0]
    out = tmp_path / "cut"
    proc = run_cli("arm26.paper", ["--out", str(out), *args], tmp_path,
                   signal_after=(10, signal.SIGINT))
    assert proc.returncode == 130, proc.stderr
    assert "when the same command runs again" in proc.stderr
    path = run_path(out, first)
    assert len(sequence(path)) == 10
    assert main(["--out", str(out), *args]) == 0
    whole = tmp_path / "whole"
    assert main(["--out", str(whole), *args]) == 0
    a, b = sequence(path), sequence(run_path(whole, first))
    assert len(a) == 62 and a == b


@pytest.mark.slow
def test_quick_study_bo_beats_random_testing(tmp_path):
    """--quick (26 runs of 10 + 40 episodes): the paper's Fig. 6 finding already holds, BO's
    evaluations are significantly better than random testing's; Fig. 7's best-so-far falls."""
    out = tmp_path / "quick"
    assert main(["--out", str(out), "--quick", "--jobs", "2", "--quiet", "--constraint",
                 "penalty"]) == 0
    manifest = json.loads((out / "study.json").read_text())
    s6 = manifest["fig6"]
    # the paper's finding is the significance; the margin is what was measured (mean_bo /
    # mean_random 0.78 at the integrator defaults of 2026-12-17, below 0.5 before them)
    assert s6["significant"] and s6["mean_bo"] < 0.85 * s6["mean_random"]
    curves = [read_run(run_path(out, r)).episodes
              for r in plan(Settings(**study_quick(), constraint="penalty"))
              if "fig7" in r.used_by]
    best = np.array([np.minimum.accumulate([e["J_total"] for e in eps]) for eps in curves])
    assert best.shape == (5, 50) and np.all(np.diff(best, axis=1) <= 0.0)
    # Fig. 7's mean curve falls below the initial design's, and most runs improve on theirs
    # within the 40 iterations. Not every run: seeds 2 and 3 of the penalty mode draw a good
    # initial design (0.0731, 0.0666) and first beat it at episodes 71 and 77 of the full runs
    # (610 episodes; their first 50 are these runs' episodes: the ask does not depend on the
    # budget), just beyond this budget
    assert best[:, -1].mean() < best[:, 9].mean()
    assert np.sum(best[:, -1] < best[:, 9]) >= 3


def study_quick() -> dict:
    from arm26.paper import QUICK

    return dict(QUICK)
