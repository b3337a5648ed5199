"""Tests that can catch what they claim (issue 12, item 4).

Each test here was written against a hand-made mutation of the product code that the rest of
the default suite let pass (the table is in docs/testing.md):

* ``simulate_batch``'s lockstep path (more than ``stragglers`` = 8 episodes, also with
  ``stragglers=0`` and ``nthread=1``) giving other numbers than ``simulate``;
* ``BayesianOptimizer`` ignoring its ``beta``; an experiment not passing ``beta`` on;
* a time-capped episode reporting "ok" instead of "not_settled"; the start window disabled;
* the run command line not passing an option on (every option is checked in the recorded
  configuration and, where it changes the numbers, in the numbers).
"""

from __future__ import annotations

import numpy as np
import pytest

import arm26
import optim
from arm26.experiment import DEFAULT_ARD, DEFAULT_MIN_DISTANCE, run_experiment
from arm26.recording import read_run

GENTLE_U = [0.15, 0.05, 0.25, 0.05, 0.2, 0.05]


# --------------------------------------------------------------------------- simulate_batch
@pytest.fixture(scope="module")
def twelve():
    """12 distinct stimulations and their single-episode trajectories (0.3 s, free-duration
    settings irrelevant), the reference of every batch form."""
    model = arm26.load_model()
    U = np.random.default_rng(12).uniform(size=(12, model.n_muscles))
    return model, U, [arm26.simulate(model, u, duration=0.3) for u in U]


@pytest.mark.parametrize("kw", [{}, {"stragglers": 0}, {"nthread": 1},
                                {"nthread": 1, "stragglers": 0}, {"stragglers": 3}],
                         ids=["default", "all-lockstep", "nthread1", "nthread1-lockstep",
                              "stragglers3"])
def test_batch_of_twelve_equals_single_bit_for_bit(twelve, kw):
    """More episodes than the default stragglers (8), so the lockstep path through
    mujoco.batch runs; every episode equals its single-episode simulation exactly."""
    model, U, singles = twelve
    batch = arm26.simulate_batch(model, U, duration=0.3, **kw)
    for k, (b, s) in enumerate(zip(batch, singles, strict=True)):
        np.testing.assert_array_equal(b.u, U[k])
        assert b.status == s.status and b.n == s.n, k
        assert b.max_abs_difference(s) == 0.0, k


def test_batch_free_duration_twelve(twelve):
    """Free duration (episodes end at different times) through the lockstep path."""
    model, U, _ = twelve
    batch = arm26.simulate_batch(model, U, time_cap=0.6, stragglers=0, nthread=1)
    for u, b in zip(U, batch, strict=True):
        s = arm26.simulate(model, u, time_cap=0.6)
        assert b.status == s.status and b.n == s.n
        assert b.max_abs_difference(s) == 0.0


def test_straggler_default_is_what_the_docs_say():
    import inspect
    from pathlib import Path

    default = inspect.signature(arm26.simulate_batch).parameters["stragglers"].default
    doc = (Path(__file__).resolve().parents[1] / "docs" / "simulation.md").read_text()
    assert f"`stragglers` = {default}" in doc


# --------------------------------------------------------------------------- episode ends
def test_time_capped_episode_is_not_settled(default_model):
    tr = arm26.simulate(default_model, GENTLE_U, time_cap=0.1)
    assert tr.status == "not_settled" and not tr.ok and tr.settle_time is None
    assert tr.t[-1] == pytest.approx(0.1)
    free = arm26.simulate(default_model, GENTLE_U, time_cap=5.0)
    assert free.status == "ok" and 0.1 < free.settle_time < 5.0


def test_start_window_ends_an_episode_that_never_moves(default_model):
    """u = the relaxed start's own stimulation keeps the arm still: the episode ends at the
    start window with status ok and settle time 0, not at the time cap."""
    from arm26.equilibrium import relaxed_start

    u0 = relaxed_start(default_model).u0
    tr = arm26.simulate(default_model, u0)
    assert tr.status == "ok" and tr.settle_time == 0.0
    assert tr.t[-1] == pytest.approx(0.5)                  # the default start_window
    short = arm26.simulate(default_model, u0, start_window=0.2)
    assert short.t[-1] == pytest.approx(0.2) and short.settle_time == 0.0
    moving = arm26.simulate(default_model, GENTLE_U, start_window=0.2)
    assert moving.t[-1] > 0.2 and moving.settle_time > 0.1


# --------------------------------------------------------------------------- beta
def _told(seed: int = 3, n: int = 8, beta: float = 0.01) -> optim.BayesianOptimizer:
    """A 2-D BO told n points of a smooth bowl (its initial design, then its own asks)."""
    bo = optim.BayesianOptimizer([[0.0, 1.0]] * 2, seed=seed, beta=beta, n_init=4, restarts=5)
    for _ in range(n):
        x = bo.ask()
        bo.tell(x, float(np.sum((x - 0.3) ** 2)))
    return bo


def test_beta_changes_the_proposal():
    """The same data, different beta: beta = 0 exploits (the proposal is near the posterior
    minimum, close to a told point); a large beta explores (farther from every told point)."""
    base = _told()
    X, y = np.asarray(base.X), np.asarray(base.y)
    proposals = {}
    for beta in (0.0, 0.01, 50.0):
        bo = optim.BayesianOptimizer([[0.0, 1.0]] * 2, seed=3, beta=beta, n_init=4, restarts=5)
        for x, v in zip(X, y, strict=True):
            bo.tell(x, float(v))
        assert bo.beta == beta
        proposals[beta] = bo.ask()
    gap = {b: np.min(np.linalg.norm(X - p, axis=1)) for b, p in proposals.items()}
    assert not np.array_equal(proposals[0.0], proposals[50.0])
    assert gap[50.0] > 2 * gap[0.0]


def test_beta_survives_state_round_trip_and_is_used():
    bo = _told(beta=2.0)
    again = optim.BayesianOptimizer.from_state(bo.state())
    assert again.beta == 2.0
    np.testing.assert_array_equal(again.ask(), bo.ask())


def test_experiment_passes_beta_to_the_optimizer(default_model, tmp_path):
    kw = {"cost": "je", "iters": 3, "n_init": 3, "duration": 0.3, "fsync": False, "seed": 7,
          "constraint": "penalty"}
    low = run_experiment(default_model, out_dir=tmp_path / "a", beta=0.01, **kw)
    high = run_experiment(default_model, out_dir=tmp_path / "b", beta=1.0, **kw)
    np.testing.assert_array_equal(low.U[:3], high.U[:3])        # same initial design
    assert not np.array_equal(low.U[3:], high.U[3:])
    bo = optim.BayesianOptimizer([[0.0, 1.0]] * 6, seed=7, beta=1.0, n_init=3, restarts=30,
                                 ard=DEFAULT_ARD, min_distance=DEFAULT_MIN_DISTANCE)
    # the run is this optimiser's; to rounding only: the run tells its initial design at once,
    # this loop one by one, so the GP's factor is built along another path (last bits)
    for u, J in zip(high.U, high.J, strict=True):
        np.testing.assert_allclose(bo.ask() if bo.n_told >= 3 else u, u, rtol=0, atol=1e-9)
        bo.tell(u, J)


# --------------------------------------------------------------------------- the command line
def _only_run(folder):
    [mcap] = sorted(folder.glob("*.mcap"))
    return mcap, read_run(mcap)


def test_every_run_option_reaches_the_run(tmp_path, model_path_setA, setA_model):
    """One run with every option of python -m arm26.run away from its default, one with the
    point task on the second geometry: the recorded configuration holds each value, and the
    numbers equal an in-process run_experiment with the same arguments."""
    from arm26.run import main
    from arm26.tasks import PointToManifold, PointToPoint

    out = tmp_path / "a"
    assert main(["--cost", "eff", "--iters", "3", "--init", "3", "--beta", "1.5",
                 "--min-distance", "0.02", "--no-ard",
                 "--restarts", "4", "--seed", "5", "--batch", "2", "--weight", "0.02",
                 "--bar-distance", "0.45", "--duration", "free", "--time-cap", "0.4",
                 "--rtol", "3e-7", "--max-step", "0.01",
                 "--constraint", "penalty", "--out", str(out), "--quiet", "--no-figures"]) == 0
    mcap, run = _only_run(out)
    c = run.config
    assert c["cost"] == "eff" and c["optimizer"] == "bo"
    assert (c["iters"], c["n_init"], c["seed"]) == (3, 3, 5)
    assert c["optimizer_settings"] == {"seed": 5, "beta": 1.5, "n_init": 3, "restarts": 4,
                                       "batch_size": 2, "min_distance": 0.02}
    assert c["cost_options"] == {"weight": 0.02}
    assert c["duration"] is None and c["sim"] == {"time_cap": 0.4, "rtol": 3e-7, "timestep": 0.01}
    assert c["constraint"]["mode"] == "penalty"
    model = arm26.load_model()
    task = PointToManifold.for_model(model, bar_distance=0.45)
    assert c["task"] == task.to_dict()
    ref = run_experiment(model, task=task, cost="eff", iters=3, n_init=3, beta=1.5, restarts=4,
                         seed=5, batch_size=2, ard=False, min_distance=0.02,
                         cost_options={"weight": 0.02},
                         sim={"time_cap": 0.4, "rtol": 3e-7, "timestep": 0.01},
                         constraint="penalty", out_dir=tmp_path / "ref",
                         fsync=False)
    assert [e["u"] for e in run.episodes] == ref.U.tolist()
    assert [e["J_total"] for e in run.episodes] == ref.J.tolist()
    assert max(run.trajectory(i).t[-1] for i in range(len(run))) <= 0.4 + 1e-9
    assert {(run.trajectory(i).meta["rtol"], run.trajectory(i).meta["timestep"])
            for i in range(len(run))} == {(3e-7, 0.01)}

    out = tmp_path / "b"
    assert main(["--model", str(model_path_setA), "--task", "point", "--target", "0.3", "0.1",
                 "--optimizer", "random", "--iters", "2", "--init", "1", "--seed", "2",
                 "--duration", "0.25", "--cost", "jee", "--tol", "0.01", "--out", str(out),
                 "--quiet", "--no-figures"]) == 0
    mcap, run = _only_run(out)
    c = run.config
    assert run.model_sha256 == setA_model.sha256
    assert c["task"] == PointToPoint(target=(0.3, 0.1)).to_dict()
    assert (c["optimizer"], c["cost"], c["duration"], c["seed"]) == ("random", "jee", 0.25, 2)
    # the integrator's defaults are recorded by value (sim.DEFAULT_RTOL, DEFAULT_MAX_STEP)
    assert c["sim"] == {"rtol": 1e-7, "timestep": 0.02}
    assert c["constraint"]["mode"] == "task" and c["constraint"]["tol"] == 0.01
    ref = run_experiment(setA_model, task=PointToPoint(target=(0.3, 0.1)), cost="jee",
                         optimizer="random", iters=2, n_init=1, seed=2, duration=0.25,
                         tol=0.01, out_dir=tmp_path / "ref2", fsync=False)
    assert [e["J_total"] for e in run.episodes] == ref.J.tolist()
    assert run.trajectory(0).t[-1] == pytest.approx(0.25)

    # --resume with --iters: the budget grows, the settings come from the file
    assert main(["--resume", str(mcap), "--iters", "4", "--quiet", "--no-figures"]) == 0
    run = read_run(mcap)
    assert len(run) == 5 and run.config["iters"] == 4


def test_settle_time_is_the_start_of_the_final_hold(default_model):
    """PAPER.md's rest: the settle time is the first sample of the last run of samples below
    settle_speed, which lasts settle_hold (10 samples of 2 ms) and ends the episode."""
    tr = arm26.simulate(default_model, GENTLE_U, time_cap=2.0)
    assert tr.status == "ok"
    hold = 10
    speed = tr.hand_speed
    assert np.all(speed[-hold:] < 1e-4) and speed[-hold - 1] >= 1e-4
    assert tr.settle_time == tr.t[-hold]


#: Accepted and rejected steps of two movements at the default settings (rtol 1e-7, 20 ms max
#: step; docs/simulation.md). Integer counts; a tolerance of 3 % absorbs an accept/reject flip
#: that a last-bit difference of another CPU's libm could cause, and nothing more: a changed
#: safety factor, growth limit or error scale moves them by 10 % or more.
STEP_COUNTS = {"gentle": (316, 66), "strong": (284, 31)}


@pytest.mark.parametrize("name,u", [("gentle", GENTLE_U),
                                    ("strong", [0.6, 0.1, 0.05, 0.4, 0.3, 0.2])])
def test_step_counts_of_the_step_size_control(default_model, name, u):
    tr = arm26.simulate(default_model, u, time_cap=2.0)
    steps, rejected = STEP_COUNTS[name]
    assert abs(tr.meta["steps"] - steps) <= 0.03 * steps, tr.meta
    assert abs(tr.meta["rejected_steps"] - rejected) <= max(2, 0.1 * rejected), tr.meta


def test_failure_penalty_is_the_documented_one(default_model, tmp_path, failing_simulation):
    """docs/run.md: worst + 0.1 * max(worst - best, |worst|, 1e-6) over the valid episodes
    before it, 1.0 before there is any - with the numbers written out, not the module's own
    constants (a test that used PENALTY_MARGIN could not catch a changed margin)."""
    res = run_experiment(default_model, cost="je", iters=3, n_init=3, duration=0.3,
                         constraint="penalty", out_dir=tmp_path, fsync=False)
    J = res.J
    assert J[0] == 1.0
    worst, best = J[1:3].max(), J[1:3].min()
    assert J[3] == worst + 0.1 * max(worst - best, abs(worst), 1e-6)


def test_default_start_posture_without_a_keyframe():
    """docs/model.md: without a keyframe 'start' the arm starts at shoulder 0, elbow pi/2."""
    import re

    from arm26.model import default_model_path, load_model_from_string

    xml = re.sub(r"\s*<keyframe>.*?</keyframe>", "", default_model_path().read_text(),
                 flags=re.S)
    model = load_model_from_string(xml)
    np.testing.assert_array_equal(model.start_qpos, [0.0, np.pi / 2])
