"""``python -m arm26.run``: the optimality-principle experiment end to end (docs/run.md).

The defaults reproduce the paper (PAPER.md, Table 2): cost ``je``, Bayesian optimisation with
10 uniform initial stimulations and 600 iterations, beta = 0.01, 30 restarts, the bar at 0.85 L,
free movement duration. Each run writes, in ``--out`` (default ``recordings/``)::

    <cost>_<optimizer>_seed<seed>_<YYYYmmdd-HHMMSS>.mcap            every episode (arm26.recording)
    <same stem>.json                                                 summary of the run
    <same stem>_paths.png, _speed.png, _stimulation.png, _best_so_far.png   figures

and prints a summary table (best u per muscle, endpoint height on the bar, J_opt, J_total, peak
speed, settle time) and the paths written. ``--cost all`` runs the nine costs of Table 1, one
file each (``--jobs N``: N at a time in separate processes).

Exit codes: 0 done; 1 a run failed; 2 bad arguments (usage message); 130 interrupted by Ctrl-C
(143 SIGTERM, 129 SIGHUP); the file is closed and can be continued with ``--resume FILE``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any, TextIO

from ._cli import unwritable_folder

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130
#: Values of --optimizer and --task.
OPTIMIZERS = ("bo", "random")
TASKS = ("manifold", "point")
#: Defaults of the options that define a run (kept None in the parser so that --resume can tell
#: which ones the user gave). Literals, so that --help imports nothing heavy; they equal
#: experiment.DEFAULT_BETA, DEFAULT_MIN_DISTANCE, DEFAULT_TOL and DEFAULT_ARD
#: (tests/test_run_cli.py checks).
DEFAULTS: dict[str, Any] = {"cost": "je", "optimizer": "bo", "iters": 600, "init": 10,
                            "beta": 1.0, "restarts": 30, "seed": 0, "task": "manifold",
                            "duration": "free", "batch": 1, "constraint": "task",
                            "tol": 0.005, "ard": True,
                            "min_distance": 0.01}
#: Figures written per run: file suffix -> what it shows.
FIGURES = {"paths": "five best hand paths, bar and start posture",
           "speed": "tangential hand speed of the best",
           "stimulation": "muscle stimulations of the best",
           "best_so_far": "best J_total so far over episodes"}
#: Progress: at most this many redraws per second on a terminal.
REFRESH_HZ = 10.0


# ============================================================================ arguments
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m arm26.run",
        description="Predict a reaching movement by minimising an optimality-principle cost "
                    "over static muscle stimulations (Wochner et al. 2020). Defaults reproduce "
                    "the paper: --cost je, BO with 10 + 600 episodes.",
        epilog="Outputs per run: <stem>.mcap (every episode), <stem>.json (summary) and "
               "<stem>_{paths,speed,stimulation,best_so_far}.png. Exit codes: 0 ok, 1 a run "
               "failed, 2 bad arguments, 130 interrupted (resume with --resume FILE).")
    a = p.add_argument
    a("--cost", help="cost key (acc, hj, aj, t, tc, en, eff, je, jee), a user "
      "'module:function' or 'path/file.py:function', or 'all' (the nine keys, one run each); "
      "default je")
    a("--optimizer", choices=OPTIMIZERS, help="bo (GP-UCB, default) or random (random testing)")
    a("--iters", type=int, help="iterations after the initial design (default 600); the "
      "budget is init + iters episodes")
    a("--init", type=int, help="initial uniform stimulations (default 10)")
    a("--beta", type=float, help="UCB weight beta (default 1; the paper's 0.01 re-runs its "
      "incumbent for most of the budget and misses the optimum: docs/optim.md)")
    a("--restarts", type=int, help="random restarts of the acquisition maximiser (default 30)")
    a("--ard", action=argparse.BooleanOptionalAction, default=None,
      help="BO: one GP length scale per muscle (automatic relevance determination, default: "
      "measured better, docs/optim.md); --no-ard: the paper's single length scale")
    a("--min-distance", type=float, metavar="DU",
      help="BO: never propose a stimulation closer than DU (Euclidean, in u) to one already "
      "run; default 0.01 (0: the paper's algorithm, which re-runs its incumbent; "
      "--beta 0.01 --min-distance 0 --no-ard is the paper's optimiser)")
    a("--seed", type=int, help="optimiser seed (default 0)")
    a("--batch", type=int, help="BO points per iteration (default 1, the paper; >1 uses the "
      "constant-liar batch)")
    a("--constraint", choices=("task", "penalty"),
      help="how the task enters: 'task' (default) = a constraint: only stimulations whose rest "
      "posture puts the hand within --tol of the bar (or point) are tried, and J_opt is "
      "minimised; 'penalty' = the paper's eq. 7 literally, J_total = miss^2 + weight * J_opt "
      "(in SI units most costs then stop 13-43 cm short of the bar, docs/study.md)")
    a("--tol", type=float, metavar="METRES",
      help="--constraint task: tolerance on the rest hand [m] (default 0.005)")
    a("--weight", type=float, help="--constraint penalty: weight of J_opt in J_total = miss^2 "
      "+ weight * J_opt (default 0.01, the paper)")
    a("--task", choices=TASKS, help="manifold (reach the bar, default) or point (--target)")
    a("--target", type=float, nargs=2, metavar=("X", "Z"),
      help="target hand position [m] of --task point")
    a("--bar-distance", type=float, metavar="METRES",
      help="bar distance from the shoulder [m] (default 0.85 L of the model)")
    a("--duration", metavar="free|SECONDS",
      help="'free' (run each movement until rest, default) or a fixed duration [s]")
    a("--time-cap", type=float, metavar="SECONDS",
      help="free duration: end a movement that has not settled after this long (default 5)")
    a("--rtol", type=float, help="relative tolerance of the integrator (default 1e-7; "
      "docs/simulation.md: the convergence study)")
    a("--max-step", type=float, metavar="SECONDS",
      help="largest integration step [s] (default 0.02; rtol 1e-6 with 0.005 are the "
      "settings before 2026-12-17)")
    a("--model", metavar="PATH", help="arm MJCF file (default: the packaged arm26.xml)")
    a("--out", metavar="DIR", help="output folder (default recordings/)")
    a("--resume", metavar="FILE", help="continue an interrupted run file (settings come from "
      "the file; --iters may raise the budget)")
    a("--jobs", type=int, default=1, help="runs in parallel for --cost all (processes; "
      "default 1)")
    a("--quiet", action="store_true", help="no progress output")
    a("--live", nargs="?", type=int, const=8765, default=None, metavar="PORT",
      help="also stream every episode to a running Foxglove app (WebSocket server on "
           "localhost, default port 8765; needs pip install 'arm26[live]')")
    a("--no-figures", action="store_true", help=argparse.SUPPRESS)
    return p


def _duration(value: str, parser: argparse.ArgumentParser) -> float | None:
    if value == "free":
        return None
    try:
        d = float(value)
    except ValueError:
        parser.error(f"--duration must be 'free' or a number of seconds > 0, got {value!r}")
    if not (math.isfinite(d) and d > 0):
        parser.error(f"--duration must be 'free' or a number of seconds > 0, got {value!r}")
    return d


def _validate(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    """Range checks argparse does not do; parser.error (exit 2) on the first problem."""
    checks = [("iters", 1), ("init", 1), ("restarts", 1), ("seed", 0), ("batch", 1),
              ("jobs", 1)]
    for name, lo in checks:
        v = getattr(args, name)
        if v is not None and v < lo:
            parser.error(f"--{name} must be >= {lo}, got {v}")
    if args.min_distance is not None and not (math.isfinite(args.min_distance)
                                              and args.min_distance >= 0):
        parser.error(f"--min-distance must be a finite number >= 0, got {args.min_distance}")
    if args.beta is not None and not (math.isfinite(args.beta) and args.beta >= 0):
        parser.error(f"--beta must be a finite number >= 0, got {args.beta}")
    if args.weight is not None and not (math.isfinite(args.weight) and args.weight >= 0):
        parser.error(f"--weight must be a finite number >= 0, got {args.weight}")
    if args.tol is not None and not (math.isfinite(args.tol) and args.tol > 0):
        parser.error(f"--tol must be a positive distance [m], got {args.tol}")
    mode = args.constraint or DEFAULTS["constraint"]
    if args.resume is None and mode == "task" and args.weight is not None:
        parser.error("--weight applies to --constraint penalty only (the task mode minimises "
                     "J_opt itself)")
    if args.resume is None and mode == "penalty" and args.tol is not None:
        parser.error("--tol applies to --constraint task only")
    if args.bar_distance is not None and not (math.isfinite(args.bar_distance)
                                              and args.bar_distance > 0):
        parser.error(f"--bar-distance must be > 0 [m], got {args.bar_distance}")
    for opt, unit in (("time_cap", " [s]"), ("rtol", ""), ("max_step", " [s]")):
        value = getattr(args, opt)
        if value is not None and not (math.isfinite(value) and value > 0):
            parser.error(f"--{opt.replace('_', '-')} must be > 0{unit}, got {value}")
    if args.target is not None and not all(math.isfinite(x) for x in args.target):
        parser.error("--target X Z must be finite numbers [m]")
    if args.model is not None and not Path(args.model).is_file():
        parser.error(f"--model: file not found: {args.model}")
    if args.resume is not None and not Path(args.resume).is_file():
        parser.error(f"--resume: file not found: {args.resume}")
    if args.live is not None and args.jobs not in (None, 1):
        parser.error("--live streams the runs of this process: use --jobs 1")
    out = Path(args.out or "recordings")
    if out.exists() and not out.is_dir():
        parser.error(f"--out: not a folder: {args.out}")
    folder = Path(args.resume).parent if args.resume is not None else out
    problem = unwritable_folder(folder)
    if problem:
        parser.error(f"{'--resume' if args.resume is not None else '--out'}: {problem}")


def _fill_defaults(args: argparse.Namespace, parser: argparse.ArgumentParser) -> None:
    task = args.task or DEFAULTS["task"]
    if task == "point" and args.target is None:
        parser.error("--task point needs --target X Z")
    if task == "manifold" and args.target is not None:
        parser.error("--target applies to --task point only")
    if task == "point" and args.bar_distance is not None:
        parser.error("--bar-distance applies to --task manifold only")
    for k, v in DEFAULTS.items():
        if getattr(args, k) is None:
            setattr(args, k, v)
    args.out = args.out or "recordings"
    args.duration_s = _duration(args.duration, parser)
    if args.time_cap is not None and args.duration_s is not None:
        parser.error("--time-cap applies to --duration free only")


def _cost_keys(spec: str, parser: argparse.ArgumentParser) -> list[str]:
    from . import costs

    if spec == "all":
        return list(costs.BUILTIN)
    try:
        return [costs.resolve(spec)]
    except ValueError as exc:
        parser.error(f"--cost: {exc}")
    return []  # unreachable


def _load_model(path: str | None, parser: argparse.ArgumentParser):
    from .model import load_model

    try:
        return load_model(path)
    except (OSError, ValueError) as exc:
        parser.error(f"--model: {exc}")
    return None  # unreachable


def _task_dict(args: argparse.Namespace, model) -> dict:
    from .tasks import PointToManifold, PointToPoint

    if args.task == "point":
        return PointToPoint(target=tuple(args.target)).to_dict()
    return PointToManifold.for_model(model, bar_distance=args.bar_distance).to_dict()


def _jobs_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list[dict]:
    """One job description (plain, picklable) per run."""
    model = _load_model(args.model, parser)
    task = _task_dict(args, model)
    from .sim import given_settings

    sim = given_settings(args.time_cap, args.rtol, args.max_step)
    return [{"cost": key, "optimizer": args.optimizer, "iters": args.iters, "n_init": args.init,
             "beta": args.beta, "restarts": args.restarts, "seed": args.seed,
             "batch_size": args.batch, "task": task, "duration": args.duration_s,
             "sim": sim, "model": args.model, "out": args.out, "resume": None,
             "figures": not args.no_figures,
             "cost_options": {} if args.weight is None else {"weight": args.weight},
             "constraint": args.constraint, "tol": args.tol, "ard": args.ard,
             "min_distance": args.min_distance}
            for key in _cost_keys(args.cost, parser)]


#: --resume: run-defining options and how to read them from the recorded configuration.
_RECORDED = {
    "cost": lambda c: c["cost"],
    "optimizer": lambda c: c["optimizer"],
    "init": lambda c: c["n_init"],
    "beta": lambda c: c["optimizer_settings"].get("beta"),
    "restarts": lambda c: c["optimizer_settings"].get("restarts"),
    "ard": lambda c: c["optimizer_settings"].get("ard", False),
    "min_distance": lambda c: c["optimizer_settings"].get("min_distance", 0.0),
    "seed": lambda c: c["seed"],
    "batch": lambda c: c["optimizer_settings"].get("batch_size"),
    "weight": lambda c: (c.get("cost_options") or {}).get("weight", 0.01),
    "constraint": lambda c: (c.get("constraint") or {}).get("mode"),
    "tol": lambda c: (c.get("constraint") or {}).get("tol"),
}


def _resume_job(args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict:
    """The job continuing ``--resume FILE``; explicit options must match the recorded run."""
    from .recording import RecordingError, read_run

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            run = read_run(args.resume)
    except (OSError, RecordingError) as exc:
        parser.error(f"--resume: {exc}")
    cfg = run.config
    if not all(k in cfg for k in ("cost", "optimizer", "optimizer_settings", "n_init", "iters")):
        parser.error(f"--resume: {args.resume} is not a run file of python -m arm26.run")
    for opt, read in _RECORDED.items():
        given = getattr(args, opt)
        if given is not None and given != read(cfg):
            parser.error(f"--resume: --{opt} {given} differs from the recorded run "
                         f"({read(cfg)}); omit it to continue the run as recorded")
    for opt in ("task", "target", "bar_distance", "duration", "model", "time_cap", "rtol",
                "max_step", "out"):
        if getattr(args, opt) is not None:
            parser.error(f"--resume: --{opt.replace('_', '-')} is taken from the run file; "
                         "omit it")
    iters = args.iters if args.iters is not None else cfg["iters"]
    if iters < 1:
        parser.error(f"--iters must be >= 1, got {iters}")
    done = len(run.episodes)
    if cfg["n_init"] + iters < done:
        parser.error(f"--iters {iters}: the run already holds {done} episodes "
                     f"(> {cfg['n_init']} + {iters})")
    return {"cost": cfg["cost"], "resume": str(args.resume), "iters": iters,
            "out": str(Path(args.resume).parent), "figures": not args.no_figures}


# ============================================================================ progress
def _clock(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "--:--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    return f"{h}:{rem // 60:02d}:{rem % 60:02d}" if h else f"{rem // 60}:{rem % 60:02d}"


class ProgressDisplay:
    """Progress on a stream: a redrawn bar on a terminal (at most REFRESH_HZ redraws per
    second), else one line per ~10 % of the episodes; nothing when disabled.

    Tracks several runs at once (``update(run_id, done, total, best_J, resumed)``); the bar shows
    the episodes of all runs, the best J of the current (or only) run and the ETA, estimated
    from the rate over the last :data:`WINDOW` episodes (BO gets slower as it learns, so the
    early ETA is optimistic).
    """

    WINDOW = 50

    def __init__(self, stream: TextIO, enabled: bool = True, tty: bool | None = None,
                 label: str = "", n_runs: int = 1):
        self.stream = stream
        self.enabled = enabled
        self.tty = stream.isatty() if tty is None else tty
        self.label = label
        self.n_runs = n_runs
        self.runs: dict[Any, tuple[int, int, float, int]] = {}
        self.labels: dict[Any, str] = {}     # run id -> name shown with its best J
        self.finished = 0
        self._t0 = time.monotonic()
        self._last_draw = -math.inf
        self._next_pct = 10
        self._history: deque[tuple[float, int]] = deque(maxlen=self.WINDOW)
        self._lock = threading.Lock()
        self._drawn = False

    def update(self, run_id: Any, done: int, total: int, best_J: float, resumed: int = 0,
               final: bool = False) -> None:
        with self._lock:
            self.runs[run_id] = (done, total, best_J, resumed)
            now = time.monotonic()
            new = self._new_done()
            if not self._history or self._history[-1][1] != new:
                self._history.append((now, new))
            if not self.enabled:
                return
            if self.tty:
                if final or now - self._last_draw >= 1.0 / REFRESH_HZ:
                    self._draw(now, run_id)
            else:
                self._lines(now, run_id)

    def run_finished(self) -> None:
        with self._lock:
            self.finished += 1

    def _new_done(self) -> int:
        return sum(d - r for d, _, _, r in self.runs.values())

    def _totals(self) -> tuple[int, int]:
        done = sum(d for d, _, _, _ in self.runs.values())
        total = sum(t for _, t, _, _ in self.runs.values())
        return done, total

    def eta(self, now: float) -> float | None:
        done, total = self._totals()
        if len(self._history) < 2:
            return None
        (t_a, n_a), (t_b, n_b) = self._history[0], self._history[-1]
        if n_b <= n_a or t_b <= t_a:
            return None
        rate = (n_b - n_a) / (t_b - t_a)
        return max(total - done, 0) / rate + (t_b - now if t_b > now else 0.0)

    def _text(self, now: float, run_id: Any, width: int = 24) -> str:
        done, total = self._totals()
        frac = done / total if total else 0.0
        filled = int(round(frac * width))
        best = self.runs[run_id][2]
        best_text = f"{best:.5g}" if math.isfinite(best) else "-"
        if run_id in self.labels:
            best_text += f" ({self.labels[run_id]})"
        runs = f" runs {self.finished}/{self.n_runs}" if self.n_runs > 1 else ""
        return (f"{self.label}{runs} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} "
                f"best J {best_text}  elapsed {_clock(now - self._t0)}  "
                f"ETA {_clock(self.eta(now))}")

    def _draw(self, now: float, run_id: Any) -> None:
        self._last_draw = now
        self.stream.write("\r" + self._text(now, run_id) + "\x1b[K")
        self.stream.flush()
        self._drawn = True

    def _lines(self, now: float, run_id: Any) -> None:
        done, total = self._totals()
        pct = 100.0 * done / total if total else 100.0
        if pct + 1e-9 >= self._next_pct:
            self.stream.write(self._text(now, run_id) + "\n")
            self.stream.flush()
            while self._next_pct <= pct + 1e-9:
                self._next_pct += 10

    def close(self) -> None:
        """End the bar's line (terminal)."""
        with self._lock:
            if self.enabled and self.tty and self._drawn:
                self.stream.write("\n")
                self.stream.flush()
                self._drawn = False


# ============================================================================ one run
_QUEUE = None   # progress queue of a worker process (set by _init_worker)
_CANCEL = None  # event set by the parent on Ctrl-C: start no further run


def _init_worker(queue, cancel) -> None:
    """Worker start: the progress queue and the cancel event; Ctrl-C is ignored between runs
    (run_experiment handles it during a run: it stops after the episode in flight). Episodes
    run on one thread here: the worker processes already share the cores, a second thread
    per episode would only contend (simulate's ``threads``, simulate_batch's ``nthread``; the
    same results either way)."""
    global _QUEUE, _CANCEL
    _QUEUE, _CANCEL = queue, cancel
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from . import sim

    sim.DEFAULT_THREADS = 1
    sim.DEFAULT_BATCH_THREADS = 1


def _queue_progress(run_id: Any) -> Callable:
    """A progress callback for a worker: at most REFRESH_HZ messages per second."""
    last = [-math.inf]

    def callback(p) -> None:
        now = time.monotonic()
        if p.done >= p.total or now - last[0] >= 1.0 / REFRESH_HZ:
            last[0] = now
            _QUEUE.put((run_id, p.done, p.total, p.best_J, p.resumed))

    return callback


def _figures(result, stem: Path) -> dict[str, str]:
    """The four figures of a run, written next to its file; {name: path}."""
    from . import plots  # Agg canvases, no pyplot: no display needed

    trajs = [t for _, _, t in result.top]
    labels = [f"#{k + 1}: episode {i}, J = {j:.4g}" for k, (i, j, _) in enumerate(result.top)]
    name = f"{result.cost}, {result.config['optimizer']}, seed {result.config['seed']}"
    task_mode = (result.config.get("constraint") or {}).get("mode") == "task"
    label = "J_opt" if task_mode else "J_total"
    figs = {
        "paths": plots.hand_paths(trajs, result.task, result.model, labels=labels,
                                  title=f"{len(trajs)} best hand paths ({name})"),
        "speed": plots.speed_profiles([result.best_traj], [f"best (episode "
                                                           f"{result.best_index})"],
                                      title=f"speed profile of the best ({name})"),
        "stimulation": plots.stimulations(result.best_u, result.model.muscle_names,
                                          title=f"stimulation of the best ({name})"),
        "best_so_far": plots.best_so_far(
            {f"{name}": result.best_so_far},
            n_init=result.config["n_init"] if result.config["optimizer"] == "bo" else None,
            title=f"best {label} so far ({name})", label=label),
    }
    return {k: str(plots.save(fig, f"{stem}_{k}.png")) for k, fig in figs.items()}


def _row(result) -> dict:
    """The summary-table row of a run."""
    s = result.summary()
    b = s["best"]
    m = b["measures"] or {}
    return {"cost": result.cost, "optimizer": result.config["optimizer"],
            "seed": result.config["seed"], "episodes": result.n_episodes,
            "mode": (result.config.get("constraint") or {}).get("mode", "penalty"),
            "J_total": b["J_total"], "J_opt": b["J_opt"],
            "height": b["endpoint_height_pct_L"], "peak_speed": m.get("peak_speed",
                                                                      b["peak_speed"]),
            "settle_time": b["settle_time"], "status": b["status"], "u": b["u"],
            "miss": (math.sqrt(b["terms"]["position"]) if "position" in b["terms"] else None),
            "timings": result.timings, "n_penalised": s["n_penalised"],
            "n_missed": s["n_missed"],
            "n_resumed": result.n_resumed, "warnings": result.warnings}


def run_job(job: dict, progress: Callable | None = None) -> dict:
    """Run (or resume) one job and write its JSON and figures; returns the table row with the
    paths under ``outputs``. Used in-process and in worker processes. A job with a ``path``
    writes that file, or continues it when it exists (its configuration must match)."""
    from .experiment import resume_experiment, run_experiment

    if job.get("resume"):
        result = resume_experiment(job["resume"], iters=job["iters"], progress=progress)
    else:
        from .model import load_model
        from .tasks import task_from_dict

        model = load_model(job["model"])
        path = job.get("path")          # a fixed file (python -m arm26.paper): continued if there
        result = run_experiment(
            model, task_from_dict(job["task"]), job["cost"], optimizer=job["optimizer"],
            iters=job["iters"], n_init=job["n_init"], beta=job["beta"],
            restarts=job["restarts"], seed=job["seed"], duration=job["duration"],
            out_dir=job["out"], progress=progress, sim=job["sim"],
            batch_size=job["batch_size"], cost_options=job.get("cost_options"), path=path,
            resume=path if path is not None and Path(path).exists() else None,
            constraint=job.get("constraint") or "task",
            tol=job.get("tol") or DEFAULTS["tol"],
            ard=DEFAULTS["ard"] if job.get("ard") is None else bool(job["ard"]),
            min_distance=job.get("min_distance") or 0.0)
    stem = result.path.resolve().with_suffix("")
    outputs = {"mcap": str(result.path.resolve())}
    if job.get("figures", True):
        outputs.update(_figures(result, stem))
    outputs["json"] = str(stem.with_suffix(".json"))
    result.save_json(outputs["json"], extra={"outputs": outputs})
    return {**_row(result), "outputs": outputs}


def _worker(job: dict, run_id: int) -> dict | None:
    if _CANCEL is not None and _CANCEL.is_set():
        return None                       # cancelled by Ctrl-C before it started
    return run_job(job, _queue_progress(run_id) if _QUEUE is not None else None)


# ============================================================================ many runs
def _name(job: dict) -> str:
    return str(job.get("label", job["cost"]))


def run_many(jobs: list[dict], n_jobs: int, display: ProgressDisplay
             ) -> tuple[list[dict], list[BaseException], list[tuple[str, BaseException]]]:
    """Run the jobs, ``n_jobs`` at a time in worker processes (1: in this process):
    ``(rows, interrupted, failed)``: the table rows of the finished runs in job order, the
    interruptions (the first one's ``signum`` is the stop signal received), and
    ``(name, exception)`` of the runs that failed (a failing run does not stop the others)."""
    n_jobs = min(n_jobs, len(jobs))
    if n_jobs > 1:
        display.labels = {i: _name(job) for i, job in enumerate(jobs)}
        return _run_parallel(jobs, n_jobs, display)
    return _run_sequential(jobs, display)


def _run_sequential(jobs: list[dict], display: ProgressDisplay) -> tuple[list, list, list]:
    from .experiment import ExperimentInterrupted

    rows, interrupted, failed = [], [], []
    for i, job in enumerate(jobs):
        def progress(p, i=i) -> None:
            display.label = p.label
            display.update(i, p.done, p.total, p.best_J, p.resumed, final=p.done >= p.total)
        try:
            rows.append(run_job(job, progress))
        except ExperimentInterrupted as exc:
            interrupted.append(exc)
            break
        except Exception as exc:  # a failing run does not stop the others
            failed.append((_name(job), exc))
        finally:
            display.run_finished()
    display.close()
    return rows, interrupted, failed


def _run_parallel(jobs: list[dict], n_jobs: int,
                  display: ProgressDisplay) -> tuple[list, list, list]:
    """Run the jobs in ``n_jobs`` worker processes; progress comes back through a queue.

    Ctrl-C: the workers stop their runs after the episode in flight (the signal is forwarded to
    them, in case it was sent to this process only) and runs not yet started are cancelled.
    """
    import multiprocessing as mp

    ctx = mp.get_context("spawn" if sys.platform == "darwin" else "fork")
    queue, cancel = ctx.Queue(), ctx.Event()
    stop = threading.Event()

    def pump() -> None:
        while not stop.is_set() or not queue.empty():
            try:
                msg = queue.get(timeout=0.1)
            except Exception:  # queue.Empty
                continue
            display.update(*msg)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    results: dict[int, Any] = {}
    cancelled = threading.Event()
    received: list[int] = []
    previous: dict = {}
    try:
        with ProcessPoolExecutor(n_jobs, mp_context=ctx, initializer=_init_worker,
                                 initargs=(queue, cancel)) as pool:
            def on_signal(signum, frame) -> None:   # workers stop gracefully on SIGINT
                if not cancelled.is_set():
                    received.append(int(signum))
                    cancelled.set()
                    cancel.set()
                    for proc in list(getattr(pool, "_processes", {}).values()):
                        with contextlib.suppress(OSError):
                            os.kill(proc.pid, signal.SIGINT)

            if threading.current_thread() is threading.main_thread():
                from .experiment import STOP_SIGNALS

                for sig in STOP_SIGNALS:
                    previous[sig] = signal.signal(sig, on_signal)
            futures = {pool.submit(_worker, job, i): i for i, job in enumerate(jobs)}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                if cancelled.is_set():
                    for f in pending:
                        f.cancel()
                for f in done:
                    results[futures[f]] = _outcome(f)
                    if results[futures[f]] is not None:
                        display.run_finished()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        stop.set()
        reader.join(timeout=2)
        display.close()
    return _collect(jobs, results, received[0] if received else None)


def _outcome(f: Future) -> Any:
    """A finished future's row, or its exception, or None if it was cancelled."""
    if f.cancelled():
        return None
    try:
        return f.result()
    except BaseException as exc:  # ExperimentInterrupted is a KeyboardInterrupt
        return exc


def _collect(jobs: list[dict], results: dict[int, Any],
             signum: int | None) -> tuple[list, list, list]:
    """(rows, interrupted, failed) in job order; ``signum``: the stop signal received, if any
    (its entry comes first in ``interrupted``: it sets the exit code)."""
    from .experiment import ExperimentInterrupted

    rows, interrupted, failed = [], [], []
    for i in sorted(results):
        r = results[i]
        if isinstance(r, ExperimentInterrupted):
            interrupted.append(r)
        elif isinstance(r, BaseException):
            failed.append((_name(jobs[i]), r))
        elif r is not None:
            rows.append(r)
    not_started = [_name(jobs[i]) for i in sorted(results) if results[i] is None]
    if signum is not None:
        stop = KeyboardInterrupt(f"runs not started: {', '.join(not_started)}"
                                 if not_started else "interrupted")
        stop.signum = signum
        interrupted.insert(0, stop)
    return rows, interrupted, failed


# ============================================================================ output
def _fmt(x: Any, spec: str) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return format(x, spec)


def summary_table(rows: Sequence[dict]) -> str:
    """The summary table: one row per run, best u per muscle by name."""
    if not rows:
        return "(no finished run)"
    muscles = list(rows[0]["u"])
    head = ["cost", "opt", "seed", "mode", "J_total", "J_opt", "miss[m]", "height[%L]",
            "v_peak[m/s]", "settle[s]"] + muscles
    table = [head]
    for r in rows:
        table.append([r["cost"], r["optimizer"], str(r["seed"]), r.get("mode", "penalty"),
                      _fmt(r["J_total"], ".5g"),
                      _fmt(r["J_opt"], ".5g"), _fmt(r.get("miss"), ".3f"),
                      _fmt(r["height"], ".1f"),
                      _fmt(r["peak_speed"], ".3f"), _fmt(r["settle_time"], ".3f")]
                     + [_fmt(r["u"].get(m), ".3f") for m in muscles])
    widths = [max(len(row[c]) for row in table) for c in range(len(head))]
    lines = ["  ".join(cell.rjust(w) if c > 0 else cell.ljust(w)
                       for c, (cell, w) in enumerate(zip(row, widths, strict=True)))
             for row in table]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def _report(rows: list[dict], out: TextIO) -> None:
    print("", file=out)
    print("best stimulation per run. mode: task = the rest posture must reach the target within "
          "--tol and J_total is J_opt; penalty = eq. 7, J_total = miss^2 + weight * J_opt;\n"
          "miss: distance of the final hand position from the target (bar or point);\n"
          "height: final hand height above the shoulder [% of the arm length L];"
          " v_peak: peak tangential hand speed;\nsettle: time the hand came to rest (- if it did "
          "not by the time cap or the run has a fixed duration)", file=out)
    print(summary_table(rows), file=out)
    for r in rows:
        t = r["timings"]
        notes = []
        if r["n_resumed"]:
            notes.append(f"{r['n_resumed']} episodes resumed from the file")
        if r["n_penalised"]:
            n_missed = r.get("n_missed", 0)
            if n_missed:
                notes.append(f"{n_missed} episodes missed the task (ended away from their "
                             "rest posture) and were penalised")
            if r["n_penalised"] - n_missed:
                notes.append(f"{r['n_penalised'] - n_missed} failed episodes penalised")
        if r["status"] != "ok":
            notes.append(f"best episode status {r['status']}")
        if r["warnings"]:
            notes.append(f"{len(r['warnings'])} kind(s) of warnings, see the JSON")
        print(f"\n{r['cost']} ({r['optimizer']}, seed {r['seed']}): {r['episodes']} episodes; "
              f"{t.get('total', 0):.1f} s (simulate {t.get('simulate', 0):.1f}, optimizer "
              f"{t.get('optimizer', 0):.1f}, cost {t.get('cost', 0):.1f}, record "
              f"{t.get('record', 0):.1f})" + ("; " + "; ".join(notes) if notes else ""),
              file=out)
        for k, p in r["outputs"].items():
            print(f"  {k:<12} {p}", file=out)


# ============================================================================ main
def resume_hint(exc: BaseException, command: str | None = None) -> str | None:
    """What to do after a run file could not be written (e.g. a full disk), or None."""
    name = getattr(exc, "filename", None) if isinstance(exc, OSError) else None
    if not name or not str(name).endswith(".mcap"):
        return None
    path = Path(name).resolve()
    if not path.is_file():
        return (f"  {path} was not created (its header was not complete); nothing was "
                "recorded. Free some space and start again.")
    again = command or f"python -m arm26.run --resume {path}"
    return (f"  {path} keeps every episode written before the error, readable; once there is "
            f"space again, continue with: {again}")


def main(argv: list[str] | None = None) -> int:
    """The command line (module docstring); returns the exit code."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
        _validate(args, parser)
        if args.resume:
            jobs = [_resume_job(args, parser)]
        else:
            _fill_defaults(args, parser)
            jobs = _jobs_from_args(args, parser)
    except SystemExit as exc:  # argparse: 2 on bad usage, 0 for --help
        return int(exc.code or 0)
    if not args.resume:
        Path(args.out).mkdir(parents=True, exist_ok=True)
    for job in jobs:
        if job.get("resume"):
            from .recording import read_run

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                cfg = read_run(job["resume"]).config
            job["n_init"] = cfg["n_init"]
    if args.live is not None:
        from .recording import live
        try:
            print(f"live: Foxglove WebSocket on ws://localhost:{live.enable(port=args.live).port}",
                  file=sys.stderr)
        except RuntimeError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    display = ProgressDisplay(sys.stderr, enabled=not args.quiet, n_runs=len(jobs))
    for i, job in enumerate(jobs):
        display.runs[i] = (0, job["n_init"] + job["iters"], math.inf, 0)
    try:
        rows, interrupted, failed = run_many(jobs, args.jobs, display)
    except KeyboardInterrupt:   # outside a run's episodes (e.g. while drawing its figures)
        display.close()
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    _report(rows, sys.stdout)
    for cost, exc in failed:
        print(f"error: run {cost!r} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        hint = resume_hint(exc)
        if hint:
            print(hint, file=sys.stderr)
    for exc in interrupted:
        path = getattr(exc, "path", None)
        if path is not None:
            path = Path(path).resolve()
            print(f"interrupted: {path} holds {exc.n_episodes} episode(s), closed and "
                  f"readable; continue with: python -m arm26.run --resume {path}",
                  file=sys.stderr)
        else:
            print(f"interrupted ({exc})", file=sys.stderr)
    if interrupted:
        return 128 + getattr(interrupted[0], "signum", 2)
    return EXIT_FAILED if failed else EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    from ._cli import run as _run_cli

    _run_cli(main)
