"""The benchmark command lines run end to end on tiny workloads (no timing is asserted: timings
live in the benchmarks, not in tests)."""

from __future__ import annotations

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
