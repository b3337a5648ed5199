"""simulate(threads=2), the pipelined episode, against the sequential one (threads=1).

The pipelined path integrates on the calling thread and evaluates the sample rows (and
decides termination and sample failures) on a second thread (docs/simulation.md). Everything
it returns must be what the sequential path returns, bit for bit: every array, the number of
rows, status, settle time and the step counters at the sequential stopping point. The chunk
size (sample rows per hand-off) is set small here so that episodes span many chunks and their
end falls on, before and after a chunk edge.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import arm26
from arm26 import sim
from arm26.equilibrium import relaxed_start

GENTLE_U = [0.15, 0.05, 0.25, 0.05, 0.2, 0.05]


def assert_identical(a, b) -> None:
    """Every field of two trajectories equal; arrays bit for bit (NaN included)."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert x.tobytes() == y.tobytes(), f.name
        else:
            assert x == y, (f.name, x, y)
    assert a.n == b.n


@pytest.fixture
def pipelined(monkeypatch):
    """simulate(threads=2) with a given chunk size, also for short episodes (which otherwise
    run sequentially); fails the test if the pipelined path did not run."""
    calls = []
    real = sim._simulate_pipelined

    def spy(plan, u, chunk):
        calls.append(chunk)
        return real(plan, u, chunk)

    monkeypatch.setattr(sim, "_simulate_pipelined", spy)
    monkeypatch.setattr(sim, "PIPELINE_MIN_ROWS", 0)

    def run(model, u, chunk, **kw):
        monkeypatch.setattr(sim, "PIPELINE_CHUNK", chunk)
        n = len(calls)
        tr = arm26.simulate(model, u, threads=2, **kw)
        assert len(calls) == n + 1, "the pipelined path did not run"
        return tr

    return run


def check(model, pipelined, u, chunks=(1, 5, 32), **kw):
    ref = arm26.simulate(model, u, threads=1, **kw)
    for chunk in chunks:
        assert_identical(pipelined(model, u, chunk, **kw), ref)
    return ref


def test_random_stimulations(default_model, pipelined):
    """Free-duration episodes that settle and that hit the cap."""
    U = np.random.default_rng(2027).uniform(size=(5, default_model.n_muscles))
    statuses = set()
    for u in [GENTLE_U, *U]:
        statuses.add(check(default_model, pipelined, u, chunks=(3, 32), time_cap=2.0).status)
    assert statuses == {"ok", "not_settled"}


def test_fixed_duration(default_model, pipelined):
    ref = check(default_model, pipelined, [0.6, 0.1, 0.05, 0.4, 0.3, 0.2], duration=0.4)
    assert ref.status == "ok" and ref.n == 201 and ref.settle_time is None


def test_capped_episode(default_model, pipelined):
    ref = check(default_model, pipelined, GENTLE_U, time_cap=0.3)
    assert ref.status == "not_settled" and ref.n == 151


def test_start_window(default_model, pipelined):
    """u = u0 never moves the arm: the episode ends at the start window, settle time 0."""
    u0 = relaxed_start(default_model).u0
    ref = check(default_model, pipelined, u0, start_window=0.2)
    assert ref.status == "ok" and ref.settle_time == 0.0 and ref.n == 101


def test_termination_at_chunk_edges(default_model, pipelined):
    """The settling sample r as the last row of a chunk, the first of the next, the one
    before the edge; and all rows in one chunk (the integrator runs on to the cap)."""
    ref = arm26.simulate(default_model, GENTLE_U, threads=1, time_cap=4.0)
    assert ref.status == "ok"
    r = ref.n - 1  # chunks hold rows 1..c, c+1..2c, ... (while far from the cap row)
    assert 2 * r < 2000
    for chunk in (r, r - 1, r + 1, r // 2, (r - 1) // 2, 10**6):
        assert_identical(pipelined(default_model, GENTLE_U, chunk, time_cap=4.0), ref)


@pytest.fixture
def patch_plan(monkeypatch):
    """Change a _Plan after it is built: patch_plan(max_evals=..., h_min=...)."""
    def patch(max_evals=None, h_min=None):
        real = sim._Plan.__init__

        def init(self, *args, **kw):
            real(self, *args, **kw)
            if max_evals is not None:
                self.max_evals = max_evals
            if h_min is not None:
                self.fopt[sim._FO_HMIN] = h_min

        monkeypatch.setattr(sim._Plan, "__init__", init)
    return patch


def test_integrator_failure_after_some_rows(default_model, pipelined, patch_plan):
    """A step-size collapse (smallest step raised to 0.1 ms) after row 120: it counts, with
    the rows and counters at the collapse."""
    patch_plan(h_min=1e-4)
    ref = check(default_model, pipelined, GENTLE_U, chunks=(1, 7, 32, 10**6), time_cap=2.0)
    assert ref.status == "failed:nonfinite" and 50 < ref.n < 500


def test_budget_against_termination(default_model, pipelined, patch_plan):
    """The evaluation budget: exhausted one evaluation before the settling sample it fails;
    at that sample or later the sample ends the episode first. With one chunk the integrator
    always runs into the budget before the worker has seen the settling row."""
    free = arm26.simulate(default_model, GENTLE_U, threads=1, time_cap=2.0)
    n_eval = free.meta["evaluations"]
    for budget, status in ((n_eval - 1, "failed:nonfinite"), (n_eval, "ok"),
                           (n_eval + 1, "ok"), (n_eval + 300, "ok")):
        patch_plan(max_evals=budget)
        ref = check(default_model, pipelined, GENTLE_U, chunks=(4, 10**6), time_cap=2.0)
        assert ref.status == status, budget
        if status == "ok":
            assert_identical(ref, free)


_INITIAL_STATE = sim._Plan.initial_state


def _bad_start(plan):
    y = _INITIAL_STATE(plan)
    y[4 + 6 + 2] = -0.01  # a negative CE length for MEF
    return y


def test_failure_at_the_initial_state(default_model, pipelined, monkeypatch):
    """Row 0 is a sample and the first stage: a non-physical start fails there."""
    monkeypatch.setattr(sim._Plan, "initial_state", _bad_start)
    ref = check(default_model, pipelined, GENTLE_U, chunks=(1, 32), duration=0.5)
    assert ref.status == "failed:nonphysical" and ref.n == 1


def _rows(tr) -> np.ndarray:
    """The trajectory's record rows (the columns of sim._FIELDS)."""
    return np.hstack([tr.t[:, None]] + [getattr(tr, f) for f in sim._FIELDS[1:]])


def test_sample_rows_and_failure_of_the_worker(default_model, monkeypatch):
    """The worker kernel on the sample states of a sequential episode reproduces its rows;
    a non-physical state at row k ends it there with that status, its row the same as the
    sequential evaluation of that state (there as the initial state, row 0; t aside)."""
    import mujoco

    plan = sim._plan(default_model, 0.2, 1e-6, None, 0.002, 5.0, 1e-4, 0.02, 0.5, True)
    u = np.asarray(GENTLE_U)
    tr = arm26.simulate(default_model, u, duration=0.2, threads=1)
    S = np.ascontiguousarray(np.hstack([tr.q, tr.qd, tr.gamma, tr.l_ce]))
    k = 40
    bad = _bad_start(plan)
    S[k] = bad

    def worker(hi):
        d = mujoco.MjData(plan.m)
        rec = np.zeros((plan.n_rows, plan.ncols))
        ist = np.zeros(sim._NIST, dtype=np.int64)
        ist[sim._ST_STARTED] = 1
        stop = np.zeros(1, dtype=np.int64)
        done = sim._evaluate_samples(
            plan.m._address, d._address, plan.P, u, S, 1, hi, np.zeros((1, 6)), plan.tid,
            plan.aid, plan.cols, d.ten_length, d.ten_velocity, d.ten_J, plan.jidx,
            d.sensordata, d.qpos, d.qvel, d.qacc, d.ctrl, rec, ist, plan.iopt, plan.fopt, stop)
        return done, rec, ist, stop

    done, rec, ist, stop = worker(k)  # rows 1..k-1: those of the sequential episode
    assert not done and stop[0] == 0 and ist[sim._ST_ROWS] == k
    assert rec[1:k].tobytes() == _rows(tr)[1:k].tobytes()

    done, rec, ist, stop = worker(k + 20)
    assert done and stop[0] == 1 and ist[sim._ST_ROWS] == k + 1
    assert sim._STATUS[int(ist[sim._ST_STATUS])] == "failed:nonphysical"
    assert not rec[k + 1:].any()
    monkeypatch.setattr(sim._Plan, "initial_state", lambda plan: bad.copy())
    start = arm26.simulate(default_model, u, duration=0.2, threads=1)
    assert start.status == "failed:nonphysical" and start.n == 1
    assert rec[k, 1:].tobytes() == _rows(start)[0, 1:].tobytes()
    assert rec[k, 0] == k * plan.sample_dt


def test_threads_keyword(default_model):
    with pytest.raises(ValueError, match="threads"):
        arm26.simulate(default_model, GENTLE_U, duration=0.1, threads=3)
    with pytest.raises(ValueError, match="threads"):
        arm26.simulate(default_model, GENTLE_U, duration=0.1, threads=True)
    assert sim.DEFAULT_THREADS in (1, 2)
    # not recorded: the trajectory's meta holds the SimOptions and the counters only
    tr = arm26.simulate(default_model, GENTLE_U, duration=0.1, threads=2)
    assert "threads" not in tr.meta


def test_worker_processes_simulate_on_one_thread(monkeypatch):
    """run --jobs / paper --jobs: each worker process runs its episodes sequentially, and any
    simulate_batch call in it (a user's code; a run itself uses simulate) on one thread."""
    from arm26 import run

    monkeypatch.setattr(sim, "DEFAULT_THREADS", 2)
    monkeypatch.setattr(sim, "DEFAULT_BATCH_THREADS", 0)
    monkeypatch.setattr(run.signal, "signal", lambda *args: None)
    monkeypatch.setattr(run, "_QUEUE", None)
    monkeypatch.setattr(run, "_CANCEL", None)
    run._init_worker("queue", "cancel")
    assert sim.DEFAULT_THREADS == 1
    assert sim.DEFAULT_BATCH_THREADS == 1  # and any simulate_batch there (runs use simulate)


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="no fork")
def test_pipelined_in_a_forked_child(default_model, pipelined):
    """run --jobs forks its workers: a child has no copy of the parent's worker thread and
    makes its own (were it reused, the episode would never finish)."""
    import os

    ref = arm26.simulate(default_model, GENTLE_U, threads=1, duration=0.3)
    assert_identical(pipelined(default_model, GENTLE_U, 8, duration=0.3), ref)  # parent's
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        code = 1
        try:
            tr = pipelined(default_model, GENTLE_U, 8, duration=0.3)
            code = 0 if tr.max_abs_difference(ref) == 0.0 and tr.meta == ref.meta else 2
        finally:
            os._exit(code)
    import signal
    import time

    deadline = time.monotonic() + 60
    while (done := os.waitpid(pid, os.WNOHANG))[0] == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    if done[0] == 0:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        pytest.fail("the pipelined episode in the forked child did not finish")
    assert os.waitstatus_to_exitcode(done[1]) == 0


def test_pipeline_constants_are_what_the_docs_say():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "simulation.md").read_text()
    assert f"`sim.PIPELINE_CHUNK` = {sim.PIPELINE_CHUNK}" in doc
    assert f"`sim.PIPELINE_MIN_ROWS` = {sim.PIPELINE_MIN_ROWS}" in doc
