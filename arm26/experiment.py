"""One optimisation run: stimulation u -> episode -> cost -> optimiser, every episode recorded.

:func:`run_experiment` is the loop of PAPER.md (Table 2) as a function, so that the command line
(``python -m arm26.run``) and sweeps share it::

    u_k = optimiser.ask()                         # BO: GP-UCB; or uniform random testing
    traj_k = simulate(model, u_k, duration)       # one at a time, also when several are asked
    J_k = task.constraint(traj_k) + 0.01 J_opt    # arm26.costs.terms
    optimiser.tell(u_k, J_k); recorder.write_episode(k, traj_k, summary_k)

Budget: ``n_init + iters`` episodes (paper: 10 + 600), for both optimisers. Bayesian optimisation
asks its ``n_init`` uniform initial points as one batch (``ask_batch``), then one point per
iteration (``batch_size`` > 1: several per iteration by the optimiser's constant-liar batch, a
deviation from the paper). Random search asks ``chunk`` points at a time (identical to single
asks). The points of an ask are simulated one after the other by :func:`arm26.simulate`, not by
:func:`arm26.simulate_batch`: the same trajectories bit for bit, and faster for asks of this size
on two cores (docs/simulation.md: 54 against 78 ms per episode on one thread, 47 against 59 ms
on two, on the study's random-testing episodes).

Failed episodes. An episode whose simulation failed (status ``failed:...``), or whose cost could
not be computed or is not finite, is told a finite penalty instead (the optimiser never sees NaN):
``J_pen = hi + PENALTY_MARGIN * max(hi - lo, |hi|, 1e-6)``, with ``hi``/``lo`` the worst/best
J_total of the valid episodes *before* it (episode order), and :data:`PENALTY_NO_FINITE` while
there is none. The penalty is recorded as the episode's ``J_total`` (what the optimiser was
told), with ``penalised: true`` and the raw value in ``J_raw``. Episodes that did not settle by the
time cap (``not_settled``) are valid: their cost is computed over the capped movement.

Recording (:mod:`arm26.recording`): one MCAP file per run. Every episode summary holds ``u``,
``J_total``, ``costs`` (every term of :func:`arm26.costs.terms`), ``J_opt``, ``penalised``,
wall-clock ``timing`` and ``opt``: the ask it came from (``group``, position ``pos``, ``size``) and,
on the first episode of each ask, the optimiser's :meth:`state` right after the ask (without the
history, which the summaries already hold) plus the asked points when there were several.

Resume (``resume=FILE``, :func:`resume_experiment`): the file's complete episodes are kept; the
optimiser is rebuilt with ``from_state`` from the last recorded post-ask state and the recorded
(u, J_total) history; points of an ask that the interruption cut short are taken from the
recorded ask. The run then continues exactly as an uninterrupted run with the same seed: the same
u, the same J, bit for bit (tests/test_run_cli.py). The budget may be raised on resume.

Ctrl-C (SIGINT; also SIGTERM and SIGHUP; when run in the main thread): the run stops after the
episode in flight, closes the file (readable, resumable; end status ``interrupted: SIGINT``) and
raises :class:`ExperimentInterrupted`. A second signal raises at once (still outside a file
write). SIGKILL cannot be caught: the file then ends after the last complete episode, which
``read_run`` and resume accept.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import inspect
import json
import math
import re
import signal
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import costs as _costs
from .model import ArmModel
from .recording import RecordingError, RunWriter, read_run
from .recording.common import _dumps
from .rest import rest_postures
from .tasks import PointToManifold, Task, task_from_dict
from .trajectory import Trajectory

__all__ = ["run_experiment", "resume_experiment", "RunResult", "Progress",
           "ExperimentInterrupted", "OPTIMIZERS", "PENALTY_MARGIN", "PENALTY_NO_FINITE",
           "default_stem"]

#: Optimiser names accepted by :func:`run_experiment`.
OPTIMIZERS = ("bo", "random")
#: How the task enters a run: "task" (default): the rest posture must fulfil the task within
#: ``tol`` (a known constraint of the optimiser), the objective is J_opt; "penalty": the
#: paper's eq. 7 literally, J_total = task.constraint + weight * J_opt.
CONSTRAINT_MODES = ("task", "penalty")
#: Default task tolerance of the "task" mode [m].
DEFAULT_TOL = 0.005
#: Default size of the pool of feasible points BO draws its initial design and restarts from.
DEFAULT_POOL = 64
#: Relative margin of the failed-episode penalty above the worst valid J_total.
PENALTY_MARGIN = 0.1
#: Penalty told for a failed episode before any valid one exists [same units as J_total].
PENALTY_NO_FINITE = 1.0
#: GP-UCB weight of arm26's runs. The paper's is 0.01 (PAPER_BETA); with it the UCB collapses
#: onto its incumbent and re-runs it for most of the budget (docs/optim.md, "Is the optimum
#: found?"), so arm26 defaults to 1, measured better on the nine costs.
DEFAULT_BETA = 1.0
PAPER_BETA = 0.01
#: Smallest distance (Euclidean, in u) of a BO proposal from every episode already run: a
#: deterministic episode teaches nothing when run again, and 1 % of stimulation is below what
#: any cost resolves (0 is the paper's algorithm).
DEFAULT_MIN_DISTANCE = 0.01
#: One GP length scale per muscle (ARD) in arm26's runs; the paper's kernel has one for all six.
#: Measured on the nine costs (task mode, seed 0, 610 episodes, docs/optim.md "Is the optimum
#: found?"): better for six, within 5 % of the best known J_opt for 7 of 9 against 5 of 9.
DEFAULT_ARD = True
#: SLSQP's ftol in the constrained acquisition polish of a task-mode BO run
#: (optim.BayesianOptimizer's ``polish_ftol``); runs recorded without the key used 1e-9.
DEFAULT_POLISH_FTOL = 1e-9
_OLD_POLISH_FTOL = 1e-9
#: Default number of points per random-search ask.
RANDOM_CHUNK = 10
#: Number of best episodes whose trajectories the result keeps (five best hand paths).
N_TOP = 5
#: Config keys that may differ between a run and its resume (the budget can be raised).
_RESUMABLE_KEYS = ("iters", "budget")
_SIM_KEYS = tuple(k for k in inspect.signature(
    lambda rtol=None, timestep=None, sample_dt=0.002, time_cap=5.0, settle_speed=1e-4,
    settle_hold=0.02, start_window=0.5: None).parameters)


class ExperimentInterrupted(KeyboardInterrupt):
    """A run stopped by Ctrl-C (or SIGTERM, SIGHUP); its file is closed, readable, resumable.

    Attributes: ``path`` (the run file), ``n_episodes`` (episodes recorded in it) and
    ``signum`` (the signal that stopped it).
    """

    def __init__(self, path: Path, n_episodes: int, signum: int = int(signal.SIGINT)):
        super().__init__(f"{path}: interrupted after {n_episodes} episode(s); continue with "
                         f"--resume {path}")
        self.path = Path(path)
        self.n_episodes = n_episodes
        self.signum = int(signum)

    def __reduce__(self):  # picklable across process pools (run.py --jobs)
        return (type(self), (self.path, self.n_episodes, self.signum))


@dataclass(frozen=True)
class Progress:
    """What a progress callback receives after every episode (and once at the start).

    Attributes:
        done, total: episodes recorded so far (resumed ones included) and the budget.
        best_J: lowest J_total so far (inf before the first episode).
        last_J: J_total of the latest episode (None at the start).
        elapsed: wall-clock seconds since this call of run_experiment started.
        resumed: episodes taken over from the file being resumed.
        label: short description of the run (cost, optimiser, seed).
    """

    done: int
    total: int
    best_J: float
    last_J: float | None
    elapsed: float
    resumed: int
    label: str


@dataclass
class RunResult:
    """The outcome of :func:`run_experiment`.

    Attributes:
        path: the MCAP run file.
        config: the run configuration as recorded (``iters`` is this call's budget).
        model, task, cost: the arm, the task and the cost key.
        U, J: every episode's stimulation (n, n_muscles) and told J_total (n,), in order.
        status: every episode's trajectory status.
        penalised: which episodes were told the failure penalty.
        missed: task mode: which episodes did not come to rest where their rest posture was
            checked (more than tol from it at the end: another basin or a capped creep);
            they are penalised too.
        rest_gap: per episode, the distance of its last sample's hand from the posture its
            stimulation comes to rest in [m] (arm26.rest; NaN for a failed episode).
        best_so_far: running minimum of J (n,).
        best_index, best_u, best_J: the best episode.
        best_terms: its cost terms (:func:`arm26.costs.terms`).
        best_traj: its Trajectory, every array at every sample (kept from the simulation, or,
            for an episode of a resumed file, re-simulated and checked against the file).
        best_measures: its movement measures (:func:`arm26.analysis.measure`), or None if the
            movement is too short to measure.
        top: the :data:`N_TOP` best episodes with distinct u as (index, J_total, Trajectory),
            best first (trajectories of resumed episodes other than the best as stored: muscle
            series at 100 Hz, see arm26.recording).
        timings: wall-clock seconds: ``total``, ``simulate``, ``cost``, ``optimizer``,
            ``record``, ``other`` (this call only; resumed episodes excluded).
        n_resumed: episodes taken over from the resumed file (0 for a fresh run).
        interrupted: False (an interrupted run raises ExperimentInterrupted instead).
        warnings: messages of warnings raised during the run (e.g. GP jitter), deduplicated.
    """

    path: Path
    config: dict
    model: ArmModel
    task: Task
    cost: str
    U: np.ndarray
    J: np.ndarray
    status: list[str]
    penalised: np.ndarray
    missed: np.ndarray
    rest_gap: np.ndarray
    best_so_far: np.ndarray
    best_index: int
    best_u: np.ndarray
    best_J: float
    best_terms: dict
    best_traj: Trajectory
    best_measures: Any
    top: list[tuple[int, float, Trajectory]]
    timings: dict
    n_resumed: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def n_episodes(self) -> int:
        """Number of episodes in the run file."""
        return int(self.J.shape[0])

    def summary(self) -> dict:
        """JSON-able summary: configuration, best episode (u by muscle, terms, measures),
        top episodes, best-so-far curve, status counts, timings and the run file."""
        names = list(self.model.muscle_names)
        tr = self.best_traj
        measures = None if self.best_measures is None else self.best_measures.to_dict()
        statuses: dict[str, int] = {}
        for s in self.status:
            statuses[s] = statuses.get(s, 0) + 1
        return {
            "run_file": str(self.path),
            "config": self.config,
            "model": {"path": None if self.model.path is None else str(self.model.path),
                      "sha256": self.model.sha256, "muscle_names": names,
                      "arm_length": self.model.arm_length,
                      "shoulder_xz": [float(x) for x in self.model.shoulder_xz]},
            "n_episodes": self.n_episodes,
            "n_resumed": self.n_resumed,
            "best": {
                "index": self.best_index,
                "J_total": self.best_J,
                "J_opt": self.best_terms.get("J_opt"),
                "u": {n: float(x) for n, x in zip(names, self.best_u, strict=True)},
                "terms": self.best_terms,
                "status": tr.status,
                "settle_time": tr.settle_time,
                "endpoint": [float(x) for x in tr.endpoint],
                "endpoint_height_pct_L": endpoint_height(tr, self.model),
                "peak_speed": float(np.max(tr.hand_speed)) if tr.n else None,
                "rest_gap": _finite_or_none(self.rest_gap[self.best_index]),
                "measures": measures,
            },
            "top": [{"index": i, "J_total": j} for i, j, _ in self.top],
            "best_so_far": [float(x) for x in self.best_so_far],
            "status_counts": statuses,
            "n_penalised": int(np.sum(self.penalised)),
            "n_missed": int(np.sum(self.missed)),
            "rest_gap": _gap_stats(self.rest_gap),
            "timings": self.timings,
            "warnings": self.warnings,
        }

    def save_json(self, path: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
        """Write :meth:`summary` (plus ``extra`` keys) as JSON, non-finite floats as strings;
        returns the path."""
        path = Path(path)
        data = {**self.summary(), **dict(extra or {})}
        path.write_text(json.dumps(json.loads(_dumps(data)), indent=1) + "\n")
        return path


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _gap_stats(gap: np.ndarray) -> dict:
    """How far the episodes' last samples are from their rest postures [m]."""
    g = gap[np.isfinite(gap)]
    if not g.size:
        return {"median": None, "max": None, "over_2mm": 0}
    return {"median": float(np.median(g)), "max": float(g.max()),
            "over_2mm": int((g > 2e-3).sum())}


def endpoint_height(traj: Trajectory, model: ArmModel) -> float | None:
    """Final hand height above the shoulder in % of the arm length (PAPER.md convention)."""
    if not traj.n:
        return None
    return float((traj.hand[-1, 1] - model.shoulder_xz[1]) / model.arm_length * 100.0)


# ============================================================================ configuration
def default_stem(cost: str, optimizer: str, seed: int, when: _dt.datetime | None = None) -> str:
    """File stem ``<cost>_<optimizer>_seed<seed>_<YYYYmmdd-HHMMSS>`` (cost made file-safe)."""
    when = when or _dt.datetime.now()
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "-", cost).strip("-.") or "cost"
    return f"{safe}_{optimizer}_seed{seed}_{when.strftime('%Y%m%d-%H%M%S')}"


def _unique_path(out_dir: Path, stem: str) -> Path:
    path = out_dir / f"{stem}.mcap"
    k = 1
    while path.exists() or path.with_name(path.name + ".tmp").exists():
        path = out_dir / f"{stem}-{k}.mcap"
        k += 1
    return path


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def _check_distance(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating) or not (
            math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def _check_ftol(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating) or not (
            math.isfinite(value) and value > 0):
        raise ValueError(f"polish_ftol must be a finite number > 0, got {value!r}")
    return float(value)


def _check_sim(sim: Mapping[str, Any] | None) -> dict:
    sim = dict(sim or {})
    unknown = sorted(set(sim) - set(_SIM_KEYS))
    if unknown:
        raise ValueError(f"unknown simulation option(s) {unknown}; valid: {', '.join(_SIM_KEYS)}")
    return sim


def _check_duration(duration: Any) -> float | None:
    if duration is None:
        return None
    d = float(duration)
    if not (math.isfinite(d) and d > 0):
        raise ValueError(f"duration must be None (free: until rest) or seconds > 0, got "
                         f"{duration!r}")
    return d


#: How a task-mode run tells J_opt to the GP: "log" (default) or "none" (J_opt itself).
TRANSFORMS = ("log", "none")


def _constraint_config(constraint: str, tol: float, pool: int, transform: str = "log") -> dict:
    if constraint not in CONSTRAINT_MODES:
        raise ValueError(f"constraint must be one of {', '.join(CONSTRAINT_MODES)}, got "
                         f"{constraint!r}")
    if constraint == "penalty":
        return {"mode": "penalty", "objective": "J_total = task.constraint + weight * J_opt"}
    tol = float(tol)
    if not (math.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive distance [m], got {tol!r}")
    if transform not in TRANSFORMS:
        raise ValueError(f"transform must be one of {', '.join(TRANSFORMS)}, got {transform!r}")
    return {"mode": "task", "tol": tol, "pool": _check_int("pool", pool, 1),
            "objective": "J_opt of stimulations whose rest posture fulfils the task within tol",
            "told": "log(J_opt)" if transform == "log" else "J_opt",
            "missed": "rest_gap > tol: penalty"}


def _make_config(model: ArmModel, task: Task, cost: str, optimizer: str, iters: int,
                 n_init: int, beta: float, restarts: int, seed: int, duration: float | None,
                 batch_size: int, chunk: int, sim: dict, cost_options: dict,
                 constraint: dict, ard: bool = False, min_distance: float = 0.0,
                 polish_ftol: float = _OLD_POLISH_FTOL) -> dict:
    settings: dict[str, Any] = {"seed": seed}
    if optimizer == "bo":
        settings.update(beta=beta, n_init=n_init, restarts=restarts, batch_size=batch_size)
        # recorded only when on, so the paper's runs keep their exact configuration
        if ard:
            settings["ard"] = True
        if min_distance > 0.0:
            settings["min_distance"] = min_distance
        if constraint["mode"] == "task" and polish_ftol != _OLD_POLISH_FTOL:
            settings["polish_ftol"] = polish_ftol
    else:
        settings.update(chunk=chunk)
    from .sim import named_settings  # imported here like this module's other uses of sim

    return {
        "cost": cost, "cost_options": cost_options, "optimizer": optimizer,
        "optimizer_settings": settings, "seed": seed, "iters": iters, "n_init": n_init,
        "budget": n_init + iters, "task": task.to_dict(), "duration": duration,
        "sim": named_settings(sim),
        "model_path": None if model.path is None else str(model.path),
        "model_sha256": model.sha256,
        "j_total": ("task.constraint + 0.01 * J_opt" if constraint["mode"] == "penalty"
                    else "J_opt (the task is a constraint on the rest posture)"),
        "penalty": {"margin": PENALTY_MARGIN, "no_finite": PENALTY_NO_FINITE},
        "constraint": constraint,
    }


def _task_constraint(config: dict, model: ArmModel, task: Task):
    """The feasible set of a task-mode run as the optimisers take it (None in penalty mode)."""
    c = config.get("constraint") or {"mode": "penalty"}
    if c["mode"] != "task":
        return None
    from .feasible import TaskConstraint, feasible_set

    return TaskConstraint(feasible_set(model, task, c["tol"]), seed=config["seed"],
                          pool_size=c["pool"], fresh=config["optimizer"] != "bo")


def _make_optimizer(config: dict, n_muscles: int, tc=None):
    import optim

    s = config["optimizer_settings"]
    bounds = [[0.0, 1.0]] * n_muscles
    cons = None
    if tc is not None:
        tol = config["constraint"]["tol"]
        cons = optim.Constraints(tc.fun, tc.sample, exact=tc.exact,
                                 name=f"rest posture within {1e3 * tol:g} mm of the target")
    if config["optimizer"] == "bo":
        return optim.BayesianOptimizer(bounds, seed=s["seed"], beta=s["beta"],
                                       n_init=s["n_init"], restarts=s["restarts"],
                                       ard=s.get("ard", False),
                                       min_distance=s.get("min_distance", 0.0),
                                       polish_ftol=s.get("polish_ftol", _OLD_POLISH_FTOL),
                                       constraints=cons)
    return optim.RandomSearch(bounds, seed=s["seed"], constraints=cons)


# ============================================================================ the loop parts
class _Penalty:
    """The failed-episode penalty (module docstring), from the valid J_total seen so far."""

    def __init__(self) -> None:
        self.lo = math.inf
        self.hi = -math.inf

    def value(self) -> float:
        if not math.isfinite(self.hi):
            return PENALTY_NO_FINITE
        return self.hi + PENALTY_MARGIN * max(self.hi - self.lo, abs(self.hi), 1e-6)

    def add(self, J: float) -> None:
        self.lo, self.hi = min(self.lo, J), max(self.hi, J)


def _rest_fields(traj: Trajectory, rest, task: Task) -> dict:
    """Where the episode's stimulation leaves the arm (arm26.rest) against where the episode
    ended: the rest hand, its distance from the last sample (a capped creep or another basin
    shows here) and the episode's own miss of the task."""
    out: dict[str, Any] = {
        "rest_x": float(rest.hand[0]), "rest_z": float(rest.hand[1]),
        "rest_q": [float(v) for v in rest.q], "rest_ok": bool(rest.ok),
        "rest_limit": [int(v) for v in rest.limit]}
    if traj.n:
        end = np.asarray(traj.hand[-1], dtype=float)
        out["rest_gap"] = float(np.linalg.norm(end - rest.hand))
        out["miss"] = _task_miss(end, task)
    return out


def _task_miss(hand: np.ndarray, task: Task) -> float:
    """A hand position's miss of the task: bar, signed x - x*; point, the distance [m]."""
    if isinstance(task, PointToManifold):
        return float(hand[0] - task.bar_x)
    return float(np.linalg.norm(np.asarray(hand) - np.asarray(task.target)))


def _evaluate(key: str, traj: Trajectory, task: Task, config: dict, st: _State,
              rest) -> dict:
    """Summary fields of one episode: J_total (the run's objective), y (told to the optimiser),
    costs, J_opt, the rest posture and the episode's own miss, penalised (+ J_raw)."""
    out: dict[str, Any] = _rest_fields(traj, rest, task)
    terms: dict[str, float] | None = None
    raw = math.nan
    mode = (config.get("constraint") or {"mode": "penalty"})["mode"]
    if not traj.status.startswith("failed"):
        try:
            terms = _costs.terms(key, traj, task, **config["cost_options"])
        except (ArithmeticError, ValueError, TypeError, KeyError, IndexError) as exc:
            out["cost_error"] = f"{type(exc).__name__}: {exc}"
    if terms is not None:
        out["costs"] = terms
        out["J_opt"] = float(terms["J_opt"])
        raw = float(terms["J_total"] if mode == "penalty" else terms["J_opt"])
        if mode == "task":
            out["J_eq7"] = float(terms["J_total"])
    if mode == "task":
        tol = config["constraint"]["tol"]
        out["rest_miss"] = _task_miss(rest.hand, task)
        out["feasible"] = bool(rest.ok and abs(out["rest_miss"]) <= tol)
        # the constraint was checked on the rest posture: an episode that did not arrive there
        # (another basin, or still creeping more than tol away at the time cap) missed anyway
        missed = (config["duration"] is None
                  and not (out.get("rest_gap", math.inf) <= tol and out["feasible"]))
        out["missed"] = bool(missed)
        if missed or not (math.isfinite(raw) and raw >= 0):
            raw_y = math.nan
        elif config["constraint"].get("told") == "J_opt":
            raw_y = raw
        else:  # J_opt spans decades over the feasible set: the GP models its logarithm
            raw_y = math.log(max(raw, 1e-300))
    else:
        missed = False
        raw_y = raw
    if math.isfinite(raw) and math.isfinite(raw_y):
        st.penalty.add(raw)
        out.update(J_total=raw, y=raw_y, penalised=False)
    elif mode == "task":
        # told +inf: the optimiser's own rule replaces it by a bit worse than the worst value
        # it holds at every fit (optim.bo.penalised_values), so an early miss is never told a
        # value that looks good; the summary keeps no "y" for it
        out.update(J_total=st.penalty.value(), penalised=True, J_raw=raw)
        out["_told"] = math.inf
    else:
        out.update(J_total=st.penalty.value(), y=st.penalty.value(), penalised=True,
                   J_raw=raw)
    return out


def _simulate(model: ArmModel, U: np.ndarray, duration: float | None,
              sim: dict) -> list[tuple[Trajectory, float]]:
    """One episode per row of U, each by :func:`arm26.simulate`, with its wall time [s]; ``sim``
    as a run records it (a run file older than the integrator defaults of 2026-12-17 names
    neither rtol nor timestep: it continues with the settings it was made with).

    Not :func:`arm26.simulate_batch`, though the trajectories would be the same bit for bit: for
    the 1-10 points of an ask its lockstep is slower on two cores (its episodes end at different
    times, and the ones left are finished on one thread; docs/simulation.md)."""
    from .sim import recorded_settings, simulate

    sim = recorded_settings(sim)
    out = []
    for u in U:
        t0 = time.perf_counter()
        traj = simulate(model, u, duration, **sim)
        out.append((traj, time.perf_counter() - t0))
    return out


#: Signals that stop a run cleanly (after the episode in flight): Ctrl-C, kill, hang-up.
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGHUP")
                     if hasattr(signal, n))


class _Interrupt:
    """Stop signals: the first asks the loop to stop after the current episode; a second raises
    KeyboardInterrupt at once, unless a file write is in progress."""

    def __init__(self) -> None:
        self.requested = False
        self.critical = False
        self.signum = int(signal.SIGINT)

    def handler(self, signum, frame) -> None:  # noqa: ARG002
        if self.requested and not self.critical:
            raise KeyboardInterrupt
        if not self.requested:
            self.signum = int(signum)
        self.requested = True

    @property
    def status(self) -> str:
        return f"interrupted: {signal.Signals(self.signum).name}"

    @contextlib.contextmanager
    def installed(self) -> Iterator[_Interrupt]:
        """The handler on every stop signal (main thread only), the previous ones restored."""
        previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                with contextlib.suppress(ValueError, OSError):  # e.g. embedded interpreters
                    previous[sig] = signal.signal(sig, self.handler)
        try:
            yield self
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    @contextlib.contextmanager
    def write(self) -> Iterator[None]:
        self.critical = True
        try:
            yield
        finally:
            self.critical = False


@dataclass
class _Clock:
    simulate: float = 0.0
    cost: float = 0.0
    optimizer: float = 0.0
    record: float = 0.0

    @contextlib.contextmanager
    def measure(self, what: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            setattr(self, what, getattr(self, what) + time.perf_counter() - t0)


@dataclass
class _State:
    """Everything the loop carries between asks."""

    opt: Any
    penalty: _Penalty
    n_done: int
    group: int
    tc: Any = None  # the task constraint of a task-mode run (arm26.feasible.TaskConstraint)
    pending: np.ndarray | None = None   # points of a cut-short ask still to simulate
    pending_group: int = -1
    pending_pos: int = 0
    best_J: float = math.inf
    kept: dict[int, tuple[float, tuple, Trajectory]] = field(default_factory=dict)

    def keep(self, index: int, J: float, u: np.ndarray, traj: Trajectory) -> None:
        """Hold the full trajectories of the N_TOP best distinct stimulations of this call
        (the file stores muscle series at 100 Hz only)."""
        key = tuple(float(x) for x in u)
        if any(k == key for _, k, _ in self.kept.values()):
            return
        self.kept[index] = (J, key, traj)
        if len(self.kept) > N_TOP:
            worst = max(self.kept, key=lambda i: (self.kept[i][0], i))
            del self.kept[worst]


def _ask_state(opt) -> dict:
    """The optimiser's state without its told history (the summaries hold that)."""
    st = opt.state()
    st.pop("X", None)
    st.pop("y", None)
    return st


def _next_ask(config: dict, st: _State, remaining: int) -> tuple:
    """(points, group, position of the first point, opt info for the first episode, ask time).

    A cut-short ask of a resumed run comes first; otherwise the optimiser is asked: BO its
    initial design in one batch, then ``batch_size`` points; random search ``chunk`` points.
    """
    if st.pending is not None:
        pts, g, pos = st.pending, st.pending_group, st.pending_pos
        st.pending = None
        return pts, g, pos, None, 0.0
    s = config["optimizer_settings"]
    if config["optimizer"] == "bo":
        n_told = st.opt.n_told
        q = s["n_init"] - n_told if n_told < s["n_init"] else s["batch_size"]
    else:
        q = s["chunk"]
    q = max(1, min(q, remaining))
    t0 = time.perf_counter()
    if st.tc is not None:
        st.tc.begin_ask()
    pts = st.opt.ask()[None, :] if q == 1 else st.opt.ask_batch(q)
    t_ask = time.perf_counter() - t0
    info: dict[str, Any] = {"state": _ask_state(st.opt)}
    if q > 1:
        info["points"] = pts.tolist()
    st.group += 1
    return pts, st.group, 0, info, t_ask


def _episode(key: str, traj: Trajectory, task: Task, config: dict, st: _State, x: np.ndarray,
             rest, clock: _Clock) -> dict:
    """Cost of one episode, told to the optimiser; returns the summary fields."""
    t0 = time.perf_counter()
    fields = _evaluate(key, traj, task, config, st, rest)
    if st.tc is not None:
        st.tc.add_told(x, rest)
    t1 = time.perf_counter()
    st.opt.tell(x, fields.pop("_told", fields.get("y")))
    clock.cost += t1 - t0
    clock.optimizer += time.perf_counter() - t1
    return fields


def _run_loop(model: ArmModel, task: Task, config: dict, writer: RunWriter, st: _State,
              total: int, clock: _Clock, intr: _Interrupt, report: Callable) -> None:
    """Ask, simulate, evaluate, tell, record until the budget is spent or Ctrl-C."""
    key = config["cost"]
    while st.n_done < total and not intr.requested:
        pts, g, pos0, info, t_ask = _next_ask(config, st, total - st.n_done)
        clock.optimizer += t_ask
        pts = pts[:total - st.n_done]
        simulated = _simulate(model, pts, config["duration"], config["sim"])
        clock.simulate += sum(t for _, t in simulated)
        with clock.measure("cost"):
            rests = rest_postures(model, pts)
        for j, (traj, t_sim) in enumerate(simulated):
            fields = _episode(key, traj, task, config, st, pts[j], rests[j], clock)
            opt_info: dict[str, Any] = {"group": g, "pos": pos0 + j, "size": pos0 + len(pts)}
            timing: dict[str, Any] = {"simulate": t_sim, "batch": len(pts)}
            if j == 0 and info is not None:
                opt_info.update(info)
                timing["ask"] = t_ask
            summary = {"u": [float(x) for x in pts[j]], **fields, "opt": opt_info,
                       "timing": timing}
            with clock.measure("record"), intr.write():
                writer.write_episode(st.n_done, traj, summary)
            st.n_done += 1
            st.best_J = min(st.best_J, fields["J_total"])
            st.keep(st.n_done - 1, fields["J_total"], pts[j], traj)
            report(fields["J_total"])
            if intr.requested:
                return


def _told(e: dict) -> float:
    """What the optimiser was told for a recorded episode (a task-mode penalty: +inf)."""
    if "y" in e:
        return float(e["y"])
    return math.inf if e.get("penalised", False) else float(e["J_total"])


def _restore(config: dict, episodes: list[dict], model: ArmModel, task: Task) -> _State:
    """Optimiser and loop state after the recorded episodes (see the module docstring)."""
    tc = _task_constraint(config, model, task)
    opt = _make_optimizer(config, model.n_muscles, tc)
    penalty = _Penalty()
    st = _State(opt=opt, penalty=penalty, n_done=len(episodes), group=-1, tc=tc)
    if not episodes:
        return st
    for e in episodes:
        if not e.get("penalised", False):
            penalty.add(float(e["J_total"]))
        st.best_J = min(st.best_J, float(e["J_total"]))
    if tc is not None:  # the anchors and pool an uninterrupted run would hold
        tc.add_told(np.array([e["u"] for e in episodes], dtype=float))
    lead_i = max(i for i, e in enumerate(episodes) if "state" in e.get("opt", {}))
    lead = episodes[lead_i]["opt"]
    state = dict(lead["state"])
    state["X"] = [list(map(float, e["u"])) for e in episodes]
    state["y"] = [_told(e) for e in episodes]
    st.opt = type(opt).from_state(state, constraints=opt.constraints)
    st.group = int(lead["group"])
    n_in_group = len(episodes) - lead_i
    size = int(lead.get("size", 1))
    if n_in_group < size:
        pts = np.array(lead["points"], dtype=float)
        st.pending, st.pending_group, st.pending_pos = pts[n_in_group:], st.group, n_in_group
    return st


def _config_differences(recorded: dict, config: dict) -> list[str]:
    """The run-defining keys (all but the budget and the model file's path) whose values
    differ, each as ``"key: recorded X, given Y"``."""
    diff = sorted(k for k in set(recorded) | set(config)
                  if k not in _RESUMABLE_KEYS and k != "model_path"
                  and json.loads(_dumps(recorded.get(k))) != json.loads(_dumps(config.get(k))))
    return [f"{k}: recorded {recorded.get(k)!r}, given {config.get(k)!r}" for k in diff]


def _check_resume_config(path: Path, recorded: dict, config: dict) -> None:
    diff = _config_differences(recorded, config)
    if diff:
        raise ValueError(f"{path}: cannot resume: the run configuration differs "
                         f"({'; '.join(diff)})")


# ============================================================================ results
def _measures(traj: Trajectory, model: ArmModel):
    from .analysis import measure

    try:
        return measure(traj, model.arm_length, tuple(model.shoulder_xz))
    except ValueError:
        return None


def _top_distinct(U: list, J: np.ndarray, k: int) -> list[int]:
    """Indices of the k lowest J with distinct u (BO often re-asks its incumbent), best first."""
    out: list[int] = []
    seen: set[tuple] = set()
    for i in np.argsort(J, kind="stable"):
        u = tuple(float(x) for x in U[i])
        if u not in seen:
            seen.add(u)
            out.append(int(i))
            if len(out) == k:
                break
    return out


def _trajectory(run, i: int, kept: Mapping[int, tuple], full: bool) -> Trajectory:
    """Episode i: from memory if this call simulated it, else from the file (``full``: the
    re-simulated, checked full-rate trajectory, falling back to the stored one)."""
    if i in kept:
        return kept[i][2]
    if full:
        with contextlib.suppress(RecordingError):
            return run.trajectory(i, full=True)
    return run.trajectory(i)


def _result(path: Path, config: dict, model: ArmModel, task: Task, n_resumed: int,
            timings: dict, caught: list[str],
            kept: Mapping[int, tuple] | None = None) -> RunResult:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = read_run(path)
    eps = run.episodes
    if not eps:
        raise ValueError(f"{path}: the run holds no episode")
    kept = kept or {}
    J = np.array([float(e["J_total"]) for e in eps])
    penalised = np.array([bool(e.get("penalised", False)) for e in eps])
    # task mode: a penalised episode (failed, or missed the task) never ranks before a valid
    # one, whatever its recorded penalty (which before the first valid episode is arbitrary)
    task_mode = (config.get("constraint") or {}).get("mode") == "task"
    J_rank = np.where(penalised, np.inf, J) if task_mode and not penalised.all() else J
    order = _top_distinct([e["u"] for e in eps], J_rank, N_TOP)
    top = [(i, float(J[i]), _trajectory(run, i, kept, full=k == 0))
           for k, i in enumerate(order)]
    best = order[0]
    best_traj = top[0][2]
    return RunResult(
        path=path, config=config, model=model, task=task, cost=config["cost"],
        U=np.array([e["u"] for e in eps], dtype=float), J=J,
        status=[str(e.get("status")) for e in eps],
        penalised=penalised, missed=np.array([bool(e.get("missed", False)) for e in eps]),
        rest_gap=np.array([float(e.get("rest_gap", math.nan)) for e in eps]),
        best_so_far=np.minimum.accumulate(J_rank), best_index=best,
        best_u=np.array(eps[best]["u"], dtype=float), best_J=float(J[best]),
        best_terms=dict(eps[best].get("costs", {})), best_traj=best_traj,
        best_measures=_measures(best_traj, model), top=top, timings=timings,
        n_resumed=n_resumed, warnings=caught)


def _label(config: dict) -> str:
    return f"{config['cost']} {config['optimizer']} seed {config['seed']}"


# ============================================================================ public API
def run_experiment(
    model: ArmModel,
    task: Task | None = None,
    cost: str = "je",
    optimizer: str = "bo",
    iters: int = 600,
    n_init: int = 10,
    beta: float = DEFAULT_BETA,
    restarts: int = 30,
    seed: int = 0,
    duration: float | None = None,
    out_dir: str | Path = "recordings",
    resume: str | Path | None = None,
    progress: Callable[[Progress], None] | None = None,
    *,
    path: str | Path | None = None,
    sim: Mapping[str, Any] | None = None,
    batch_size: int = 1,
    chunk: int = RANDOM_CHUNK,
    cost_options: Mapping[str, Any] | None = None,
    fsync: bool = True,
    constraint: str = "task",
    tol: float = DEFAULT_TOL,
    pool: int = DEFAULT_POOL,
    transform: str = "log",
    ard: bool = DEFAULT_ARD,
    min_distance: float = DEFAULT_MIN_DISTANCE,
    polish_ftol: float = DEFAULT_POLISH_FTOL,
) -> RunResult:
    """Run one optimisation (module docstring) and record it; returns a :class:`RunResult`.

    Args:
        model: the arm (:func:`arm26.load_model`).
        task: :class:`~arm26.tasks.PointToManifold` (default: the bar at 0.85 L of ``model``)
            or :class:`~arm26.tasks.PointToPoint`.
        cost: a key of :data:`arm26.costs.COSTS` or ``"module:function"``.
        optimizer: ``"bo"`` (GP-UCB) or ``"random"`` (uniform random testing).
        iters, n_init: the budget is ``n_init + iters`` episodes (paper: 10 + 600).
        beta, restarts: UCB weight and acquisition restarts (BO only; default 1 and 30; the
            paper's beta is 0.01, :data:`PAPER_BETA`).
        ard: BO only: one GP length scale per muscle (default) or, False, the paper's single
            one.
        min_distance: BO only: no proposal closer than this (Euclidean, in u) to an episode
            already run (default 0.01; 0: the paper's algorithm, which repeats its incumbent).
        polish_ftol: BO in task mode: SLSQP's ftol when it polishes the acquisition's best
            starts under the constraint (docs/optim.md).
        seed: seeds the optimiser (the simulations are deterministic).
        duration: None (free: each movement runs until rest) or a fixed duration [s].
        out_dir: folder of the run file, named by :func:`default_stem` (unless ``path``).
        resume: a run file to continue (its configuration must match, except the budget).
        progress: called with a :class:`Progress` after every episode.
        path: the run file to create (instead of a name in ``out_dir``).
        sim: extra keywords of :func:`arm26.simulate` (rtol, time_cap, sample_dt, ...).
        batch_size: BO points per iteration after the initial design (1: the paper).
        chunk: random-search points per ask.
        cost_options: keywords of the cost function (e.g. ``smoothness="jerk"``).
        fsync: sync the run file to disk in the background, at most once a second (power-loss
            safety; a killed process loses only the episode in flight either way; see
            arm26.recording).
        constraint: "task" (default): only stimulations whose rest posture fulfils the task
            within ``tol`` are asked (arm26.feasible), and the objective J_total is J_opt;
            "penalty": the paper's eq. 7 literally, J_total = task term + weight * J_opt.
        tol: the task tolerance of the "task" mode [m] (default 5 mm).
        pool: number of feasible points BO draws its initial design and restarts from.
        transform: task mode: what the GP is told, "log" (log J_opt, default) or "none".

    Raises:
        ValueError: a bad argument (the message names it), or a resume file whose recorded
            configuration or model differs.
        ExperimentInterrupted: Ctrl-C; the file is closed and resumable.
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"optimizer must be one of {', '.join(OPTIMIZERS)}, got {optimizer!r}")
    iters = _check_int("iters", iters, 1)
    n_init = _check_int("n_init", n_init, 1)
    restarts = _check_int("restarts", restarts, 1)
    seed = _check_int("seed", seed, 0)
    batch_size = _check_int("batch_size", batch_size, 1)
    chunk = _check_int("chunk", chunk, 1)
    beta = float(beta)
    if not (math.isfinite(beta) and beta >= 0):
        raise ValueError(f"beta must be a finite number >= 0, got {beta!r}")
    duration = _check_duration(duration)
    key = _costs.resolve(cost)
    task = PointToManifold.for_model(model) if task is None else task
    config = _make_config(model, task, key, optimizer, iters, n_init, beta, restarts, seed,
                          duration, batch_size, chunk, _check_sim(sim), dict(cost_options or {}),
                          _constraint_config(constraint, tol, pool, transform),
                          ard=_check_bool("ard", ard),
                          min_distance=_check_distance("min_distance", min_distance),
                          polish_ftol=_check_ftol(polish_ftol))
    json.loads(_dumps(config))  # JSON-able, else TypeError now rather than mid-run
    if resume is not None:
        return _execute(model, task, config, Path(resume), progress, fsync, resume=True)
    out = Path(out_dir) if path is None else Path(path).parent
    out.mkdir(parents=True, exist_ok=True)
    target = (Path(path) if path is not None
              else _unique_path(out, default_stem(key, optimizer, seed)))
    return _execute(model, task, config, target, progress, fsync, resume=False)


def resume_experiment(path: str | Path, iters: int | None = None,
                      progress: Callable[[Progress], None] | None = None, *,
                      fsync: bool = True) -> RunResult:
    """Continue the run in ``path`` with its recorded configuration, model and task.

    ``iters``: the new iteration budget (default: the recorded one); it may be larger than the
    recorded one (the run is extended) but not smaller than what was already done.
    """
    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = read_run(path)
    config = dict(run.config)
    for k in ("cost", "optimizer", "optimizer_settings", "iters", "n_init", "task"):
        if k not in config:
            raise ValueError(f"{path}: not a run of arm26.experiment (config lacks {k!r})")
    mode = (config.get("constraint") or {}).get("mode")
    if mode not in CONSTRAINT_MODES:
        raise ValueError(f"{path}: the run file does not say which constraint mode made it "
                         f"(config 'constraint' is {config.get('constraint')!r}; known modes: "
                         f"{', '.join(CONSTRAINT_MODES)}); it cannot be resumed")
    if iters is not None:
        config["iters"] = _check_int("iters", iters, 1)
        config["budget"] = config["n_init"] + config["iters"]
    _costs.resolve(config["cost"])
    model = run.model()
    task = task_from_dict(config["task"])
    return _execute(model, task, config, path, progress, fsync, resume=True)


def _file_error(exc: OSError, path: Path) -> OSError:
    """``exc`` naming the run file (a full disk's EFBIG/ENOSPC from a write names none)."""
    if exc.filename is not None:
        return exc
    return type(exc)(exc.errno, f"{exc.strerror or exc} (writing the run file)", str(path))


def _execute(model: ArmModel, task: Task, config: dict, path: Path,
             progress: Callable[[Progress], None] | None, fsync: bool,
             resume: bool) -> RunResult:
    t_start = time.perf_counter()
    clock = _Clock()
    if resume:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            _check_resume_config(path, read_run(path).config, config)
            try:
                writer = RunWriter.resume(path, model=model, fsync=fsync, config_update={
                    k: config[k] for k in _RESUMABLE_KEYS})
            except OSError as exc:
                raise _file_error(exc, path) from exc
        episodes = list(writer.episodes)
    else:
        try:
            writer = RunWriter(path, config, model, fsync=fsync)
        except OSError as exc:
            raise _file_error(exc, path) from exc
        episodes = []
    total = config["n_init"] + config["iters"]
    label = _label(config)
    caught: list[str] = []
    intr = _Interrupt()
    n_resumed = len(episodes)
    st = _State(opt=None, penalty=_Penalty(), n_done=n_resumed, group=-1)
    try:
        st = _restore(config, episodes, model, task)

        def report(last: float | None) -> None:
            if progress is not None:
                progress(Progress(done=st.n_done, total=max(total, st.n_done), best_J=st.best_J,
                                  last_J=last, elapsed=time.perf_counter() - t_start,
                                  resumed=n_resumed, label=label))

        report(None)
        with intr.installed(), warnings.catch_warnings(record=True) as wlist:
            warnings.simplefilter("always")
            try:
                _run_loop(model, task, config, writer, st, total, clock, intr, report)
            finally:
                caught = sorted({f"{w.category.__name__}: {w.message}" for w in wlist})
    except KeyboardInterrupt:
        writer.close(status=intr.status)
        raise ExperimentInterrupted(path, writer.n_episodes, intr.signum) from None
    except BaseException as exc:
        if not isinstance(exc, OSError):
            writer.__exit__(type(exc), exc, None)
            raise
        # e.g. the disk is full: closing cannot write the footer either; the file stays
        # readable up to its last complete episode. Say which file.
        with contextlib.suppress(OSError):
            writer.__exit__(type(exc), exc, None)
        raise _file_error(exc, path) from exc
    interrupted = intr.requested and st.n_done < total
    writer.close(status=intr.status if interrupted else "finished")
    if interrupted:
        raise ExperimentInterrupted(path, st.n_done, intr.signum)
    timings = {"simulate": clock.simulate, "cost": clock.cost, "optimizer": clock.optimizer,
               "record": clock.record}
    timings["total"] = time.perf_counter() - t_start
    timings["other"] = timings["total"] - sum(v for k, v in timings.items() if k != "total")
    timings["episodes"] = st.n_done - n_resumed
    return _result(path, config, model, task, n_resumed, timings, caught, st.kept)


def load_result(path: str | Path) -> RunResult:
    """A :class:`RunResult` rebuilt from a finished run file (no simulation; timings empty)."""
    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = read_run(path)
    return _result(path, dict(run.config), run.model(), task_from_dict(run.config["task"]),
                   0, {}, [])


def stimulations_by_name(result: RunResult) -> dict[str, float]:
    """The best stimulation as {muscle name: u}."""
    return {n: float(x) for n, x in zip(result.model.muscle_names, result.best_u, strict=True)}
