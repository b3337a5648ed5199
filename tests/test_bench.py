"""The benchmark command lines run end to end on tiny workloads (no timing is asserted: timings
live in the benchmarks, not in tests)."""

from __future__ import annotations

import json

import pytest

from arm26.bench import main


def test_bench_sim_tiny(capsys):
    code = main(["sim", "--episodes", "3", "--duration", "0.05", "--repeat", "1"])
    out = capsys.readouterr().out
    assert code in (0, 1)  # 1 only reports a missed target
    for row in ("bare mj_step, Euler", "simulate, per evaluation", "simulate_batch x3"):
        assert row in out
    assert "evaluations per episode" in out


def test_bench_bo_tiny(capsys):
    assert main(["bo", "--n", "15", "--iters", "2", "--no-ref"]) == 0
    assert "ms/iter" in capsys.readouterr().out


def test_bench_record_tiny(capsys, tmp_path):
    code = main(["record", "--episodes", "2", "--repeat", "1", "--duration", "0.1",
                 "--dir", str(tmp_path), "--run", "1"])
    assert code in (0, 1)
    out = capsys.readouterr().out
    for row in ("inside write_episode", "the worst case", "without recording",
                "with recording", "600-episode run file"):
        assert row in out
    assert list(tmp_path.iterdir()) == []          # scratch files removed


def test_bench_record_without_the_run(capsys, tmp_path):
    code = main(["record", "--episodes", "2", "--repeat", "1", "--duration", "0.1",
                 "--dir", str(tmp_path), "--run", "0"])
    assert code in (0, 1)
    out = capsys.readouterr().out
    assert "target <= 10%" in out and "without recording" not in out
    assert main(["record", "--run", "-1"]) == 2


@pytest.mark.parametrize("argv", [[], ["nope"]])
def test_bench_usage(argv, capsys):
    assert main(argv) == 2


# --------------------------------------------------------------------------- bench run / study
TINY_STUDY = ["--iters", "2", "--init", "2", "--repeats", "2", "--compare", "2", "--time-cap",
              "0.3", "--fixed-duration", "0.3", "--quiet", "--constraint", "penalty"]
# (penalty mode, as in test_paper.py: 0.3 s movements never arrive at their rest posture)


def test_bench_run_tiny(capsys):
    """Both modes run as child processes; a small budget is timed but not judged."""
    assert main(["run", "--iters", "1", "--init", "2", "--repeat", "1", "--check"]) == 0
    out = capsys.readouterr().out
    for row in ("machine probe", "task #1", "penalty #1", "task / penalty, per repeat",
                "target <= 60 s: applies to the default run (cost je, the default budget), "
                "not checked"):
        assert row in out
    line = next(x for x in out.splitlines() if x.strip().startswith("task #1"))
    assert line.split()[-1] == "0"                    # missed episodes of the task-mode run


def test_bench_study_tiny(capsys, tmp_path):
    from arm26.study import Settings, plan

    out = tmp_path / "s"
    assert main(["study", "--out", str(out), *TINY_STUDY]) == 0
    text = capsys.readouterr().out
    n = len(plan(Settings(iters=2, n_init=2, repeats=2, compare=2, time_cap=0.3,
                          fixed_duration=0.3, constraint="penalty")))
    assert f"its {n} runs" in text and "jobs x wall / sum of the runs" in text
    assert "applies to the full task-mode study with --jobs 2, not checked" in text
    assert len(list((out / "runs").glob("*.json"))) == n and (out / "study.json").is_file()
    with pytest.raises(SystemExit) as exc:                 # it would continue, not be timed
        main(["study", "--out", str(out), *TINY_STUDY])
    assert exc.value.code == 2


def test_target_line():
    from arm26.bench_run import target_line

    assert target_line(59.0, 60.0, "s", True, "x") == ("  target <= 60 s: met", True)
    assert target_line(61.0, 60.0, "s", True, "x") == ("  target <= 60 s: MISSED", False)
    assert target_line(61.0, 60.0, "s", False, "x")[1] is True


def test_run_and_study_summaries(tmp_path):
    from arm26.bench_run import run_summary, study_summary

    timings = {"simulate": 20.0, "optimizer": 25.0, "record": 4.0, "cost": 1.0, "total": 51.0}
    (tmp_path / "a.json").write_text(json.dumps(
        {"timings": timings, "best": {"J_total": 7.03}, "n_episodes": 610, "n_missed": 3}))
    s = run_summary(tmp_path)
    assert s["optimizer"] == 25.0 and s["best_J"] == 7.03 and s["missed"] == 3
    (tmp_path / "b.json").write_text(json.dumps({"timings": {"total": 9.0}}))
    assert study_summary(tmp_path) == {"n": 2, "sum": 60.0, "max": 51.0, "min": 9.0}
    with pytest.raises(RuntimeError, match="expected one run JSON, found 2"):
        run_summary(tmp_path)
    with pytest.raises(RuntimeError, match="no run JSON"):
        study_summary(tmp_path / "empty")


def test_timed_command_failure_names_the_command(capsys):
    from arm26.bench_run import timed_command

    with pytest.raises(RuntimeError, match=r"arm26.run --cost nope exited with 2"):
        timed_command(["arm26.run", "--cost", "nope"])
    assert main(["run", "--cost", "nope", "--iters", "1", "--init", "2", "--repeat", "1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: python -m arm26.run --cost nope --constraint task") and (
        "exited with 2" in err)


@pytest.mark.parametrize("argv", [["run", "--repeat", "0"], ["run", "--init", "0"],
                                  ["study", "--jobs", "0"], ["study", "--report-only"],
                                  ["study", "--shard", "0/2"]])
def test_bench_run_and_study_usage(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2


def test_an_interrupted_command_is_reported_not_measured(monkeypatch, capsys, tmp_path):
    """Ctrl-C reaches the timed child too (exit 130): the bench says so and exits 130; a study
    with --out is told how to continue."""
    import subprocess

    from arm26 import bench_run

    def interrupted(cmd, **kw):
        return subprocess.CompletedProcess(cmd, 130, stdout="", stderr="")

    monkeypatch.setattr(bench_run.subprocess, "run", interrupted)
    assert main(["run", "--iters", "1", "--init", "2", "--repeat", "1"]) == 130
    assert "interrupted: nothing measured" in capsys.readouterr().err
    out = tmp_path / "s"
    assert main(["study", "--out", str(out), "--quick"]) == 130
    err = capsys.readouterr().err
    assert f"python -m arm26.paper --out {out} --jobs 2 --quick" in err


def test_option_value():
    from arm26.bench_run import _option

    assert _option(["--constraint", "penalty"], "--constraint") == "penalty"
    assert _option(["--quiet", "--constraint=task"], "--constraint") == "task"
    assert _option(["--model", "penalty.xml"], "--constraint") is None


def test_compare_studies_run_by_run(tmp_path, capsys):
    """bench study --baseline: the median ratios over the runs with the same results, the
    runs whose results differ named; --existing compares two finished studies."""
    from arm26.bench_run import compare_studies

    def write(folder, name, total, sim, J, n=610):
        (folder / "runs").mkdir(parents=True, exist_ok=True)
        t = {"total": total, "simulate": sim, "optimizer": total - sim - 1.0, "record": 0.5,
             "cost": 0.5}
        (folder / "runs" / f"{name}.json").write_text(json.dumps(
            {"timings": t, "best": {"J_total": J}, "n_episodes": n}))

    old, new = tmp_path / "old", tmp_path / "new"
    for name, total, J in (("a", 50.0, 7.0), ("b", 60.0, 8.0), ("c", 40.0, 9.0)):
        write(old, name, total, total / 2, J)
    write(new, "a", 55.0, 27.5, 7.0)          # 1.1x in every phase but record and cost
    write(new, "b", 66.0, 33.0, 8.0)
    write(new, "c", 20.0, 10.0, 9.5)          # other results: not the same work
    write(new, "d", 10.0, 5.0, 1.0)           # not in the baseline
    c = compare_studies(new / "runs", old / "runs")
    assert c["n"] == 3 and c["same"] == 2 and c["differ"] == ["c"]
    assert c["ratio"]["total"] == pytest.approx(1.1) and c["ratio"]["simulate"] == (
        pytest.approx(1.1))
    assert c["ratio"]["record"] == pytest.approx(1.0) and c["range"] == (
        pytest.approx(1.1), pytest.approx(1.1))
    assert c["runs"]["c"]["total"] == pytest.approx(0.5)
    assert main(["study", "--baseline", str(old), "--existing", str(new)]) == 0
    out = capsys.readouterr().out
    assert "3 runs in both, 2 with the same best J and episodes" in out
    assert "median 1.10x" in out and "results differ in 1: c" in out
    with pytest.raises(RuntimeError, match="no run in both"):
        compare_studies(new / "runs", tmp_path / "none")
    for argv in (["study", "--existing", str(new)], ["study", "--baseline", str(tmp_path)]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
