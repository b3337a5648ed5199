"""What determinism means (issue 12, item 5; README "Determinism", docs/recording.md).

* Same machine, same library versions: identical. Two fresh processes (different hash seeds
  and thread settings) make bit-for-bit the same run: every u, J_total and stored array.
* Other CPUs or library versions: each recorded episode re-simulates within
  ``replay --verify``'s tolerance; BO runs may then diverge (a tiny difference in one J_total
  changes the next proposal), so only the episodes, not whole BO sequences, are promised.
  ``--verify`` reports the differences, per array, not only pass/fail.
"""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest
from _faultkit import env

import arm26
from arm26.recording import RunWriter, read_run
from arm26.replay import EXIT_MISMATCH, main

ARGS = ["--iters", "5", "--init", "3", "--beta", "1.0", "--time-cap", "0.6", "--constraint",
        "penalty", "--quiet", "--no-figures"]
#: the default (task) mode: fixed 0.3 s episodes keep its rest-posture constraint quick
TASK_ARGS = ["--iters", "3", "--init", "3", "--duration", "0.3", "--quiet", "--no-figures"]


def _run_in_fresh_process(out, args=ARGS, **extra_env) -> None:
    proc = subprocess.run([sys.executable, "-m", "arm26.run", *args, "--out", str(out)],
                          env={**env(), **extra_env}, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("mode", ["penalty", "task"])
def test_same_machine_and_versions_give_identical_runs(tmp_path, mode):
    """A BO run (penalty mode: free duration, beta 1, a new point every iteration; task mode:
    the default), twice in fresh processes with different PYTHONHASHSEED and thread settings:
    identical bit for bit."""
    args = ARGS if mode == "penalty" else TASK_ARGS
    _run_in_fresh_process(tmp_path / "a", args, PYTHONHASHSEED="1")
    _run_in_fresh_process(tmp_path / "b", args, PYTHONHASHSEED="987", OMP_NUM_THREADS="1",
                          OPENBLAS_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    [a], [b] = sorted((tmp_path / "a").glob("*.mcap")), sorted((tmp_path / "b").glob("*.mcap"))
    ra, rb = read_run(a), read_run(b)
    n = 8 if mode == "penalty" else 6
    assert len(ra) == len(rb) == n
    if mode == "penalty":
        assert len({tuple(e["u"]) for e in ra.episodes}) == n
    for i, (ea, eb) in enumerate(zip(ra.episodes, rb.episodes, strict=True)):
        assert ea["u"] == eb["u"] and ea["J_total"] == eb["J_total"], i
        assert ea["costs"] == eb["costs"], i
        ta, tb = ra.trajectory(i), rb.trajectory(i)
        assert ta.status == tb.status and ta.n == tb.n
        assert ta.max_abs_difference(tb) == 0.0, i


def test_verify_reports_the_difference_per_array(tmp_path, default_model, capsys):
    """A stored q nudged by 1e-6: --verify names the array and the size of the difference,
    fails at the default tolerance (1e-9), passes at 1e-5 and still reports it."""
    path = tmp_path / "nudged.mcap"
    with RunWriter(path, {"note": "test"}, default_model, fsync=False,
                   muscle_series="exact") as w:
        for k, u in enumerate(([0.3] * 6, [0.2, 0.1, 0.3, 0.1, 0.2, 0.1])):
            traj = arm26.simulate(default_model, u, duration=0.2)
            if k == 1:
                traj.q[7, 1] += 1e-6
            w.write_episode(k, traj, {"u": list(map(float, u)), "J_total": float(k)})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert main([str(path), "--verify"]) == EXIT_MISMATCH
    out = capsys.readouterr().out
    assert "episode     0: max |difference| = 0  ok" in out
    assert "MISMATCH (in q); over the tolerance: q 1e-06" in out
    assert "largest |difference| per array over 2 episode(s): t 0, q 1e-06, qd 0," in out
    assert main([str(path), "--verify", "--tolerance", "1e-5"]) == 0
    out = capsys.readouterr().out
    assert "all 2 episode(s) match (tolerance 1e-05)" in out and "q 1e-06" in out


@pytest.mark.parametrize("fn", ["sin", "exp"])
def test_libm_is_not_needed_for_expected_values(fn):
    """Expected values in tests must not come from the CPU's libm/SIMD (issue 12: np.sin and
    np.exp differ by 1 ulp between machines). A guard on how this suite builds synthetic
    inputs: exact arithmetic on dyadic rationals is the same on every IEEE-754 CPU."""
    x = np.arange(-64, 65) / 64.0                   # exact in binary
    y = (x * x * 3 - x) / 8                         # exact: no rounding at all
    assert np.array_equal(y * 8, x * x * 3 - x)
    assert getattr(np, fn)(0.0) in (0.0, 1.0)       # the only values we rely on libm for
