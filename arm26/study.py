"""The paper's whole study (PAPER.md, "Analyses the paper reports"): the runs it needs, where
their files go, and the figures and tables made from them (docs/study.md).

``python -m arm26.paper`` is the command line. The pieces, usable from Python:

* :class:`Settings`: the study's knobs (budget, repeats, the fixed duration of Fig. 4, the
  point-to-point target of Fig. S1, the model); the defaults are the paper's.
* :func:`plan`: the runs (:class:`StudyRun`), in a fixed order, each named by what defines it
  (``manifold_je_bo_seed3``). Each run is one file ``<out>/runs/<id>.mcap`` written by
  :func:`arm26.experiment.run_experiment`; same settings, same file contents, wherever it runs.
* :func:`run_state`: "missing", "partial" (to be continued) or "done" for a run's file; a file
  made with other settings is refused (:class:`StudyError`), never overwritten.
* :func:`jobs`: the job descriptions of :func:`arm26.run.run_many` for the runs not done.
* :func:`make_report`: from the finished files, Figs. 3-7, S1, S2, Table S1, the statistics of
  Fig. 6 and 7, ``report.md`` (every figure and table with its caption) and ``study.json``.

The runs (defaults: 51 files, 31 110 episodes):

==============================  ===========================================================
``manifold_<cost>_bo_seed0``    the nine costs of Table 1, point-to-manifold (Figs. 3, 5,
                                Table S1, Fig. S2; je and jee also Fig. 4)
``manifold_je_bo_seed0_T1``     je with a fixed duration of 1 s (Fig. 4)
``manifold_je_bo_seed<k>``      k = 1 .. repeats - 1: the repeated BO runs of Fig. 7 (the first
                                ``compare`` of them, with seed 0, are the BO runs of Fig. 6)
``manifold_je_random_seed<k>``  k = 0 .. compare - 1: random testing (Fig. 6)
``point_<cost>_bo_seed0``       the nine costs on a point-to-point task (Fig. S1)
==============================  ===========================================================
"""

from __future__ import annotations

import csv
import json
import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .experiment import (
    DEFAULT_ARD,
    DEFAULT_BETA,
    DEFAULT_MIN_DISTANCE,
    DEFAULT_POOL,
    RANDOM_CHUNK,
    RunResult,
    _config_differences,
    _constraint_config,
    _make_config,
    load_result,
)
from .model import ArmModel
from .recording import RecordingError, read_run
from .recording.common import _dumps
from .tasks import PointToManifold, PointToPoint, Task

#: Fig. 3 shows these eight costs; Fig. 5 the ninth, jee.
FIG3_COSTS = ("acc", "hj", "aj", "t", "tc", "en", "eff", "je")
ALL_COSTS = FIG3_COSTS + ("jee",)
#: Table S1 / Fig. S2: the measures compared with recorded movements, with their labels.
TABLE_MEASURES = (("endpoint_height", "endpoint height [% L]"),
                  ("curvature", "max. signed curvature [1]"),
                  ("peak_speed", "peak speed [m/s]"),
                  ("skewness", "skewness of the speed profile [1]"))
#: Fig. 6: significance level of Student's t-test (PAPER.md).
ALPHA = 0.01
#: The figures of the report: file name -> caption.
FIGURES = {
    "fig3_paths.png": "Fig. 3: the five best hand paths of each of the eight costs acc ... je "
                      "(point-to-manifold, BO, seed 0), with the bar and the start posture.",
    "fig4_speed.png": "Fig. 4: tangential hand speed of the best movement of je (free "
                      "duration), je with a fixed duration, and jee.",
    "fig5_jee_paths.png": "Fig. 5: the five best hand paths of jee.",
    "fig6_random_vs_bo.png": "Fig. 6: J_total of every evaluation of the random-testing runs "
                             "and of the BO runs (cost je); boxes at the quartiles, whiskers "
                             "at 1.5 IQR, triangles at the means.",
    "fig7_convergence.png": "Fig. 7: best J_total so far over the episodes, mean +- sd of the "
                            "repeated BO runs (cost je).",
    "figS1_point_paths.png": "Fig. S1: the five best hand paths of each cost on the "
                             "point-to-point task.",
    "figS2_measures.png": "Fig. S2: the movement measures of each cost's best movement (bars), "
                          "with the recorded movements' mean +- sd when given.",
}


#: What J is in each constraint mode (report captions).
J_MEANING = {
    "task": "J_opt (task mode: only stimulations whose rest posture puts the hand within the "
            "tolerance of the bar are evaluated, and J is the cost of Table 1 itself)",
    "penalty": "J_total = miss^2 + weight * J_opt (penalty mode: the paper's eq. 7)",
}


def captions(settings: Settings) -> dict[str, str]:
    """The figure captions for the study's constraint mode."""
    out = dict(FIGURES)
    if settings.constraint == "task":
        out["fig6_random_vs_bo.png"] = (
            "Fig. 6: J_opt of every evaluation that fulfilled the task (rest hand within "
            f"{1e3 * settings.tol:g} mm of the bar and the movement arrived there) of the "
            "random-testing runs and of the BO runs (cost je; both sample the same feasible "
            "set); boxes at the quartiles, whiskers at 1.5 IQR, triangles at the means.")
        out["fig7_convergence.png"] = (
            "Fig. 7: best J_opt so far over the episodes (lowest J_opt of the evaluations that "
            "fulfilled the task), mean +- sd of the repeated BO runs (cost je).")
    return out


class StudyError(ValueError):
    """A study directory that does not fit the settings, or a report with runs missing."""


#: Settings that must be > 0 when given (the others >= 0, or any finite number).
_POSITIVE = ("fixed_duration", "time_cap", "rtol", "max_step")


@dataclass(frozen=True)
class Settings:
    """What the study runs. Defaults: the paper (PAPER.md, Table 2 and the analyses).

    Attributes:
        iters, n_init: the budget of every run, ``n_init + iters`` episodes (10 + 600).
        repeats: BO runs of je for Fig. 7 (30), seeds 0 .. repeats - 1.
        compare: random-testing runs and BO runs of je compared in Fig. 6 (3 each).
        beta, restarts: GP-UCB settings (1, 30; the paper's beta is 0.01, docs/optim.md).
        min_distance: no BO proposal closer than this to an episode already run (0.01 in u;
            0: the paper's algorithm).
        ard: one GP length scale per muscle (default) or, False, the paper's single one.
        fixed_duration: the fixed movement duration [s] of the je variant of Fig. 4 (1 s).
        point_height: the target of the point-to-point task (Fig. S1), on the bar's line at this
            height above the shoulder [% of the arm length L] (0: shoulder height; the paper
            gives no point, this is our choice, docs/study.md).
        model: MJCF file (None: the packaged arm).
        time_cap: the simulator's time cap [s] (None: its default, 5 s).
        rtol, max_step: the integrator's tolerance and largest step [s] (None: the
            simulator's defaults, 1e-7 and 0.02 s; docs/simulation.md).
        weight: the J_opt weight of the penalty mode (None: the paper's 0.01).
        constraint: "task" (default): every run constrained to stimulations whose rest posture
            fulfils the task within ``tol`` (J_total is J_opt); "penalty": the paper's eq. 7.
        tol: the task tolerance of the task mode [m].
    """

    iters: int = 600
    n_init: int = 10
    repeats: int = 30
    compare: int = 3
    beta: float = DEFAULT_BETA
    min_distance: float = DEFAULT_MIN_DISTANCE
    ard: bool = DEFAULT_ARD
    restarts: int = 30
    fixed_duration: float = 1.0
    point_height: float = 0.0
    model: str | None = None
    time_cap: float | None = None
    rtol: float | None = None
    max_step: float | None = None
    weight: float | None = None
    constraint: str = "task"
    tol: float = 0.005

    def __post_init__(self) -> None:
        if self.constraint not in ("task", "penalty"):
            raise ValueError(f"constraint must be 'task' or 'penalty', got {self.constraint!r}")
        if self.constraint == "task" and self.weight is not None:
            raise ValueError("weight applies to the penalty mode only (constraint='penalty')")
        if not isinstance(self.ard, bool | np.bool_):
            raise ValueError(f"ard must be True or False, got {self.ard!r}")
        if not (math.isfinite(float(self.tol)) and self.tol > 0):
            raise ValueError(f"tol must be a positive distance [m], got {self.tol!r}")
        for name, low in (("iters", 1), ("n_init", 1), ("repeats", 1), ("compare", 2),
                          ("restarts", 1)):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
        for name, ok in (("beta", self.beta >= 0), ("min_distance", self.min_distance >= 0),
                         ("fixed_duration", self.fixed_duration > 0),
                         ("point_height", True),
                         ("time_cap", self.time_cap is None or self.time_cap > 0),
                         ("rtol", self.rtol is None or self.rtol > 0),
                         ("max_step", self.max_step is None or self.max_step > 0),
                         ("weight", self.weight is None or self.weight >= 0)):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(float(v)) and ok):
                raise ValueError(f"{name} must be a finite number"
                                 f"{' > 0' if name in _POSITIVE else ''}, "
                                 f"got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class StudyRun:
    """One optimisation run of the study; ``id`` names its file."""

    id: str
    task: str              # "manifold" or "point"
    cost: str
    optimizer: str         # "bo" or "random"
    seed: int
    duration: float | None  # None: free duration
    used_by: tuple[str, ...] = field(default=())


def _run_id(task: str, cost: str, optimizer: str, seed: int, duration: float | None) -> str:
    tail = "" if duration is None else f"_T{duration:g}".replace(".", "p")
    return f"{task}_{cost}_{optimizer}_seed{seed}{tail}"


def plan(settings: Settings) -> list[StudyRun]:
    """The study's runs, in a fixed order (module docstring); each once, with the figures and
    tables that use it."""
    uses: dict[tuple, list[str]] = {}

    def need(task, cost, optimizer, seed, duration, what) -> None:
        uses.setdefault((task, cost, optimizer, seed, duration), []).append(what)

    for cost in ALL_COSTS:
        need("manifold", cost, "bo", 0, None, "fig3" if cost in FIG3_COSTS else "fig5")
        need("manifold", cost, "bo", 0, None, "tableS1")
    for cost in ("je", "jee"):
        need("manifold", cost, "bo", 0, None, "fig4")
    need("manifold", "je", "bo", 0, settings.fixed_duration, "fig4")
    for seed in range(max(settings.repeats, settings.compare)):
        if seed < settings.repeats:
            need("manifold", "je", "bo", seed, None, "fig7")
        if seed < settings.compare:
            need("manifold", "je", "bo", seed, None, "fig6")
    for seed in range(settings.compare):
        need("manifold", "je", "random", seed, None, "fig6")
    for cost in ALL_COSTS:
        need("point", cost, "bo", 0, None, "figS1")
    return [StudyRun(_run_id(*key), *key, used_by=tuple(dict.fromkeys(what)))
            for key, what in uses.items()]


def run_path(out: str | Path, run: StudyRun) -> Path:
    """The file of a run: ``<out>/runs/<id>.mcap``."""
    return Path(out) / "runs" / f"{run.id}.mcap"


def load_study_model(settings: Settings) -> ArmModel:
    """The arm of the study (``settings.model``, or the packaged one)."""
    from .model import load_model

    return load_model(settings.model)


def task_of(run: StudyRun, settings: Settings, model: ArmModel) -> Task:
    """The run's task: the bar at 0.85 L, or the point on the bar's line at ``point_height``."""
    bar = PointToManifold.for_model(model)
    if run.task == "manifold":
        return bar
    z = float(model.shoulder_xz[1]) + settings.point_height / 100.0 * model.arm_length
    return PointToPoint(target=(bar.bar_x, z))


def _sim(settings: Settings) -> dict:
    from .sim import given_settings

    return given_settings(settings.time_cap, settings.rtol, settings.max_step)


def _cost_options(settings: Settings) -> dict:
    return {} if settings.weight is None else {"weight": float(settings.weight)}


def job(run: StudyRun, settings: Settings, out: str | Path, model: ArmModel) -> dict:
    """The job of :func:`arm26.run.run_job` that makes (or continues) the run's file."""
    path = run_path(out, run)
    return {"cost": run.cost, "optimizer": run.optimizer, "iters": settings.iters,
            "n_init": settings.n_init, "beta": settings.beta, "restarts": settings.restarts,
            "seed": run.seed, "batch_size": 1, "task": task_of(run, settings, model).to_dict(),
            "duration": run.duration, "sim": _sim(settings), "model": settings.model,
            "out": str(path.parent), "path": str(path), "resume": None, "figures": False,
            "cost_options": _cost_options(settings), "label": run.id,
            "constraint": settings.constraint, "tol": settings.tol,
            "min_distance": settings.min_distance, "ard": settings.ard}


def _plain(x: Any) -> Any:
    return json.loads(_dumps(x))


def run_state(run: StudyRun, settings: Settings, out: str | Path, model: ArmModel) -> str:
    """``"missing"``, ``"partial"`` (fewer episodes than the budget, or not closed: the next
    study call continues it) or ``"done"``. Raises :class:`StudyError` if the file is not a run
    of these settings (another cost, seed, task, model, ...) or holds more episodes."""
    path = run_path(out, run)
    if not path.exists():
        return "missing"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            rec = read_run(path)
    except (RecordingError, OSError) as exc:
        raise StudyError(f"{path}: not a readable run file ({exc}); move it away to redo the "
                         "run") from None
    # the configuration run_experiment would record for this run, compared as a resume does
    planned = _make_config(model, task_of(run, settings, model), run.cost, run.optimizer,
                           settings.iters, settings.n_init, settings.beta, settings.restarts,
                           run.seed, run.duration, 1, RANDOM_CHUNK, _sim(settings),
                           _cost_options(settings),
                           _constraint_config(settings.constraint, settings.tol, DEFAULT_POOL),
                           ard=settings.ard, min_distance=settings.min_distance)
    diff = _config_differences(rec.config, planned)
    if diff:
        raise StudyError(f"{path} was made with other settings ({'; '.join(diff)}); use "
                         "another --out or move the file away")
    budget = settings.n_init + settings.iters
    n = len(rec.episodes)
    if n > budget:
        raise StudyError(f"{path} holds {n} episodes, more than the budget {budget} "
                         f"({settings.n_init} + {settings.iters}); use another --out or raise "
                         "--iters")
    return "done" if n == budget and rec.complete else "partial"


def jobs(settings: Settings, out: str | Path, runs: Sequence[StudyRun] | None = None,
         model: ArmModel | None = None) -> tuple[list[dict], dict[str, str]]:
    """The jobs for the runs (default: all of :func:`plan`) that are not done, and every run's
    state by id."""
    model = load_study_model(settings) if model is None else model
    runs = plan(settings) if runs is None else runs
    states = {r.id: run_state(r, settings, out, model) for r in runs}
    return [job(r, settings, out, model) for r in runs if states[r.id] != "done"], states


def shard(runs: Sequence[StudyRun], index: int, count: int) -> list[StudyRun]:
    """Shard ``index`` of ``count`` (0-based): every count-th run from ``index`` on, so that
    ``count`` machines each running their shard make the whole study once."""
    if not (count >= 1 and 0 <= index < count):
        raise ValueError(f"shard must be I/N with 0 <= I < N, got {index}/{count}")
    return [r for k, r in enumerate(runs) if k % count == index]


# ============================================================================ the report
def collect(settings: Settings, out: str | Path,
            model: ArmModel | None = None) -> dict[str, RunResult]:
    """Every run's :class:`~arm26.experiment.RunResult`, read from its finished file (the best
    movement re-simulated and checked, arm26.recording). Raises :class:`StudyError` naming the
    runs that are missing or unfinished."""
    model = load_study_model(settings) if model is None else model
    runs = plan(settings)
    states = {r.id: run_state(r, settings, out, model) for r in runs}
    missing = [rid for rid, s in states.items() if s != "done"]
    if missing:
        shown = ", ".join(missing[:6]) + (f" and {len(missing) - 6} more" if len(missing) > 6
                                          else "")
        raise StudyError(f"{len(missing)} of {len(runs)} runs are not finished in "
                         f"{Path(out) / 'runs'}: {shown}; run python -m arm26.paper with the "
                         "same settings (or its --shard jobs) first")
    return {r.id: load_result(run_path(out, r)) for r in runs}


def _top(result: RunResult) -> list:
    return [t for _, _, t in result.top]


def _best_of(results: Mapping[str, RunResult], task: str, costs: Sequence[str]
             ) -> list[tuple[str, RunResult]]:
    return [(c, results[_run_id(task, c, "bo", 0, None)]) for c in costs]


def fig6_statistics(bo: Sequence[np.ndarray], random: Sequence[np.ndarray]) -> dict:
    """Student's t-test (equal variances) on the mean J_total of every evaluation, pooled over
    the BO runs and over the random-testing runs (PAPER.md Fig. 6), at :data:`ALPHA`; with the
    per-run means and medians."""
    from scipy import stats

    a = np.concatenate([np.asarray(x, dtype=float) for x in bo])
    b = np.concatenate([np.asarray(x, dtype=float) for x in random])
    t, p = stats.ttest_ind(a, b, equal_var=True)
    return {"test": "Student's t-test, two-sided, equal variances, on every evaluation's "
                    "J_total pooled per optimiser",
            "alpha": ALPHA, "t": float(t), "p": float(p), "significant": bool(p < ALPHA),
            "n_bo": int(a.size), "n_random": int(b.size),
            "mean_bo": float(a.mean()), "mean_random": float(b.mean()),
            "run_means_bo": [float(np.mean(x)) for x in bo],
            "run_means_random": [float(np.mean(x)) for x in random],
            "run_medians_bo": [float(np.median(x)) for x in bo],
            "run_medians_random": [float(np.median(x)) for x in random]}


def p_text(p: float) -> str:
    """``p = 0.0123``, or ``p < 1e-300`` where the p-value underflows to 0."""
    return f"p = {p:.3g}" if p > 0 else "p < 1e-300"


def measures_table(results: Mapping[str, RunResult], reference: list | None = None
                   ) -> list[dict]:
    """Table S1: per cost, J_total, J_opt, the miss (distance of the final hand position from
    the bar [m]) and the measures of its best point-to-manifold movement (every measure
    of :func:`arm26.analysis.measure`) and, with ``reference`` (Measures of recorded
    movements), each one's error against their mean (``<measure>_error``, and ``_z`` in units
    of their sd)."""
    from .analysis import compare

    rows = []
    for cost, res in _best_of(results, "manifold", ALL_COSTS):
        pos = res.best_terms.get("position")
        row: dict[str, Any] = {"cost": cost, "J_total": res.best_J,
                               "J_opt": res.best_terms.get("J_opt"),
                               "miss": math.sqrt(pos) if pos is not None else None}
        m = res.best_measures
        for key, _ in TABLE_MEASURES:
            row[key] = getattr(m, key) if m is not None else None
        row["time_to_peak"] = m.time_to_peak if m is not None else None
        row["duration"] = m.duration if m is not None else None
        for name, x in zip(res.model.muscle_names, res.best_u, strict=True):
            row[f"u_{name}"] = float(x)
        if reference and m is not None:
            errs = compare(m, reference)
            for key, _ in TABLE_MEASURES:
                row[f"{key}_error"] = errs[key]["error"]
                row[f"{key}_z"] = errs[key]["z"]
        rows.append(row)
    return rows


def _fmt(x: Any, spec: str = ".4g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec) if isinstance(x, float | int) else str(x)


def _markdown_table(rows: list[dict], columns: Sequence[tuple[str, str]]) -> str:
    head = "| " + " | ".join(label for _, label in columns) + " |"
    rule = "|" + "---|" * len(columns)
    body = ["| " + " | ".join(_fmt(r.get(k)) for k, _ in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body])


def make_report(settings: Settings, out: str | Path, results: Mapping[str, RunResult],
                reference: list | None = None, reference_name: str | None = None) -> dict:
    """Write the figures, Table S1 (CSV and Markdown), ``report.md`` and ``study.json`` into
    ``out``; returns the content of ``study.json``. ``reference``: Measures of recorded
    movements (:func:`arm26.analysis.measure` of :func:`~arm26.analysis.load_trials_csv`)."""
    from . import plots
    from .analysis import summarize
    from .recording import environment

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    any_result = next(iter(results.values()))
    model = any_result.model

    def panels(task: str, names: Sequence[str]) -> list:
        return [(f"{c}: J = {r.best_J:.4g}", _top(r), r.task) for c, r in
                _best_of(results, task, names)]

    n_top = len(_top(any_result))
    figs = {
        "fig3_paths.png": plots.hand_path_panels(
            panels("manifold", FIG3_COSTS), model, ncols=4,
            title=f"{n_top} best hand paths per cost (point-to-manifold, BO)"),
        "fig5_jee_paths.png": plots.hand_paths(
            _top(results[_run_id("manifold", "jee", "bo", 0, None)]), any_result.task, model,
            title=f"jee: {n_top} best hand paths"),
        "figS1_point_paths.png": plots.hand_path_panels(
            panels("point", ALL_COSTS), model, ncols=3,
            title=f"{n_top} best hand paths per cost (point-to-point, BO)"),
    }
    je = results[_run_id("manifold", "je", "bo", 0, None)]
    je_fixed = results[_run_id("manifold", "je", "bo", 0, settings.fixed_duration)]
    jee = results[_run_id("manifold", "jee", "bo", 0, None)]
    figs["fig4_speed.png"] = plots.speed_profiles(
        [je.best_traj, je_fixed.best_traj, jee.best_traj],
        ["je, free duration", f"je, T = {settings.fixed_duration:g} s", "jee, free duration"],
        title="speed profiles of the best movements")
    bo_runs = [results[_run_id("manifold", "je", "bo", s, None)] for s in range(settings.compare)]
    rnd_runs = [results[_run_id("manifold", "je", "random", s, None)]
                for s in range(settings.compare)]
    def evaluations(r: RunResult) -> np.ndarray:
        # task mode: the J_opt of the evaluations that fulfilled the task (the penalised ones
        # carry a penalty, not a cost); penalty mode: every told J_total
        return r.J[~r.penalised] if settings.constraint == "task" else r.J

    stats6 = fig6_statistics([evaluations(r) for r in bo_runs],
                             [evaluations(r) for r in rnd_runs])
    stats6["excluded_penalised"] = {"bo": int(sum(r.penalised.sum() for r in bo_runs)),
                                    "random": int(sum(r.penalised.sum() for r in rnd_runs))}
    verdict = "significant" if stats6["significant"] else "not significant"
    ylabel = "J_opt" if settings.constraint == "task" else "J_total"
    figs["fig6_random_vs_bo.png"] = plots.boxplots(
        {"random": [evaluations(r) for r in rnd_runs], "BO": [evaluations(r) for r in bo_runs]},
        ylabel=ylabel,
        title=f"every evaluation, cost je: t-test {p_text(stats6['p'])} ({verdict} at "
              f"{ALPHA:g})")
    curves = np.vstack([results[_run_id("manifold", "je", "bo", s, None)].best_so_far
                        for s in range(settings.repeats)])
    curves[~np.isfinite(curves)] = np.nan  # task mode: no evaluation fulfilled the task yet
    figs["fig7_convergence.png"] = plots.best_so_far(
        curves, n_init=settings.n_init, label=ylabel,
        title=f"best {ylabel} so far, {settings.repeats} BO runs of je")
    table = measures_table(results, reference)
    ref_stats = summarize(reference) if reference else None
    figs["figS2_measures.png"] = plots.measure_bars(
        {r["cost"]: r for r in table}, TABLE_MEASURES, reference=ref_stats,
        title="measures of each cost's best movement"
              + (f" vs {reference_name}" if reference_name else ""))
    written = {name: str(plots.save(fig, out / name)) for name, fig in figs.items()}

    muscles = list(model.muscle_names)
    columns = [("cost", "cost"), ("J_total", "J_total"), ("J_opt", "J_opt"),
               ("miss", "miss [m]")] + \
        [(k, label) for k, label in TABLE_MEASURES] + [("time_to_peak", "time to peak [1]"),
                                                         ("duration", "duration [s]")] + \
        [(f"u_{n}", f"u {n}") for n in muscles]
    if reference:
        columns += [(f"{k}_error", f"{k} error") for k, _ in TABLE_MEASURES]
    with open(out / "tableS1.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[k for k, _ in columns], extrasaction="ignore")
        w.writeheader()
        for r in table:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k, _ in columns})
    table_md = _markdown_table(table, columns)
    (out / "tableS1.md").write_text(table_md + "\n")

    final = curves[:, -1][np.isfinite(curves[:, -1])]
    stats7 = {"runs": settings.repeats, "final_mean": float(final.mean()),
              "final_sd": float(final.std()), "final_min": float(final.min()),
              "final_max": float(final.max())}
    names = list(model.muscle_names)
    runs = [{"id": r.id, "file": str(run_path(out, r)), "used_by": list(r.used_by),
             "best_J": results[r.id].best_J, "best_index": results[r.id].best_index,
             "best_u": dict(zip(names, map(float, results[r.id].best_u), strict=True)),
             "n_episodes": results[r.id].n_episodes} for r in plan(settings)]
    manifest = {"settings": settings.to_dict(), "environment": environment(),
                "model": {"sha256": model.sha256, "path": None if model.path is None
                          else str(model.path)},
                "reference": reference_name, "figures": written, "fig6": stats6, "fig7": stats7,
                "tableS1": table, "runs": runs}
    (out / "study.json").write_text(json.dumps(_plain(manifest), indent=1) + "\n")
    (out / "report.md").write_text(_report_md(settings, manifest, table_md))
    return manifest


def provenance(env: dict) -> str:
    """'arm26 X (git C), MuJoCo Y, Python Z' from an environment record; an installed package
    (no git checkout) says so instead of printing a placeholder."""
    commit = env.get("git_commit")
    if commit:
        git = f"git {commit[:10]}" + (", with local changes" if env.get("git_dirty") == "true"
                                      else "")
    else:
        git = "not from a git checkout"
    return (f"arm26 {env.get('arm26_version', 'unknown version')} ({git}), MuJoCo "
            f"{env.get('mujoco_version', 'unknown version')}, Python "
            f"{env.get('python_version', 'unknown version')}")


def _report_md(settings: Settings, manifest: dict, table_md: str) -> str:
    s6, s7, env = manifest["fig6"], manifest["fig7"], manifest["environment"]
    budget = f"{settings.n_init} + {settings.iters}"
    lines = [
        "# arm26 study report",
        "",
        f"Made by `python -m arm26.paper` from {len(manifest['runs'])} runs of {budget} "
        f"episodes each (files in `runs/`); {provenance(env)}, {env.get('created_utc', '')}; "
        f"model SHA-256 "
        f"{manifest['model']['sha256'][:12]}. Settings: "
        + ", ".join(f"{k} = {v}" for k, v in settings.to_dict().items()) + ".",
        "",
    ]
    lines += [f"Constraint mode: **{settings.constraint}**. J below is "
              f"{J_MEANING[settings.constraint]}.", ""]
    for name, caption in captions(settings).items():
        lines += [f"![{name}]({name})", "", f"*{caption}*", ""]
        if name.startswith("fig6"):
            lines += [f"Fig. 6 statistics: {s6['test']}: t = {s6['t']:.4g}, {p_text(s6['p'])} "
                      f"({'significant' if s6['significant'] else 'not significant'} at "
                      f"{s6['alpha']:g}); mean J BO {s6['mean_bo']:.4g} "
                      f"(n = {s6['n_bo']}), random testing {s6['mean_random']:.4g} "
                      f"(n = {s6['n_random']}).", ""]
        if name.startswith("fig7"):
            lines += [f"Fig. 7: after {budget} episodes the best J is "
                      f"{s7['final_mean']:.4g} +- {s7['final_sd']:.3g} (mean +- sd over "
                      f"{s7['runs']} runs; range {s7['final_min']:.4g} .. "
                      f"{s7['final_max']:.4g}).", ""]
    ref = manifest["reference"]
    lines += ["## Table S1: measures of each cost's best movement (point-to-manifold)", "",
              table_md, "",
              (f"Errors against the recorded movements of {ref}." if ref else
               "No recorded movements were given (`--human FILE.csv`), so the table has the "
               "measures without their errors."), ""]
    by_id = {r["id"]: r for r in manifest["runs"]}
    names = list(next(iter(by_id.values()))["best_u"])
    rows = [{"run": rid, "J_total": r["best_J"], **r["best_u"]} for rid, r in by_id.items()
            if rid.endswith("_bo_seed0")]
    lines += ["## Best stimulation of each cost (BO, seed 0)", "",
              _markdown_table(rows, [("run", "run"), ("J_total", "J_total")]
                              + [(n, f"u {n}") for n in names]), "",
              "Every run's best J_total and u are in `study.json`; every episode in "
              "`runs/<run>.mcap` (`python -m arm26.replay runs/<run>.mcap`).", ""]
    return "\n".join(lines)
