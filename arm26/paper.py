"""``python -m arm26.paper``: the whole study of the paper, regenerated (docs/study.md).

One command makes every run the paper's analyses need (:mod:`arm26.study`: 51 runs of 10 + 600
episodes with the defaults) and then the report: Figs. 3-7, S1, S2, Table S1, the t-test of
Fig. 6, ``report.md`` and ``study.json`` in ``--out`` (default ``study/``)::

    python -m arm26.paper --jobs 2                   # everything, two runs at a time
    python -m arm26.paper --quick                    # a small version in a few minutes
    python -m arm26.paper --list                     # the runs and their state

Interrupted (Ctrl-C, a killed job): run the same command again; finished runs are kept,
unfinished ones continue where their file ends, with results identical to an uninterrupted run.

On a cluster (a file system shared by the machines): run ``--shard I/N`` for I = 0 .. N-1 (any
N; N = the number of runs gives one run per task), then ``--report-only`` once::

    sbatch --array=0-50 --wrap \
        'python -m arm26.paper --out /shared/study --shard $SLURM_ARRAY_TASK_ID/51'
    python -m arm26.paper --out /shared/study --report-only

Exit codes: 0 done; 1 a run failed or runs are missing for the report; 2 bad arguments or a
study directory made with other settings; 130 interrupted (143 SIGTERM, 129 SIGHUP).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
#: --quick: a small study with the same runs and figures (minutes instead of hours).
QUICK = {"iters": 40, "repeats": 5, "compare": 3}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m arm26.paper",
        description="Regenerate the study of Wochner et al. 2020: every run its figures need, "
                    "then Figs. 3-7, S1, S2 and Table S1 (defaults: the paper's settings).",
        epilog="Outputs in --out: runs/<id>.mcap and .json (one per run), fig*.png, tableS1.csv "
               "and .md, report.md, study.json. Exit codes: 0 ok, 1 a run failed or runs "
               "missing, 2 bad arguments or settings that do not fit --out, 130 interrupted "
               "(run the same command again to continue).")
    a = p.add_argument
    a("--out", default="study", help="output folder (default study/)")
    a("--jobs", type=int, default=1, help="runs at the same time, in separate processes "
      "(default 1)")
    a("--iters", type=int, help="BO iterations per run after the initial design (default 600)")
    a("--init", type=int, help="initial uniform stimulations per run (default 10)")
    a("--repeats", type=int, help="BO runs of je for Fig. 7 (default 30)")
    a("--compare", type=int, help="random-testing and BO runs of je for Fig. 6 (default 3)")
    a("--fixed-duration", type=float, help="fixed duration [s] of the je variant of Fig. 4 "
      "(default 1)")
    a("--point-height", type=float, help="target height of the point-to-point task (Fig. S1) "
      "on the bar's line, above the shoulder [%% of the arm length] (default 0)")
    a("--constraint", choices=("task", "penalty"), default="task",
      help="'task' (default): every run only tries stimulations whose rest posture puts the "
      "hand within --tol of the bar (or point) and minimises J_opt; 'penalty': the paper's "
      "eq. 7 literally, J_total = miss^2 + weight * J_opt (docs/study.md has both)")
    a("--tol", type=float, default=0.005, help="task tolerance [m] of --constraint task "
      "(default 0.005)")
    a("--weight", type=float, help="--constraint penalty: weight of J_opt in J_total "
      "(default 0.01, the paper)")
    a("--beta", type=float, help="UCB weight of every BO run (default 1; the paper's 0.01 "
      "collapses onto its incumbent: docs/optim.md)")
    a("--min-distance", type=float, metavar="DU", help="no BO proposal closer than DU (in u) "
      "to an episode already run (default 0.01; 0 = the paper's algorithm)")
    a("--ard", action=argparse.BooleanOptionalAction, default=None, help="one GP length scale "
      "per muscle in every BO run (default; --no-ard: the paper's single one, docs/optim.md)")
    a("--time-cap", type=float, help="longest free movement [s] (default: the simulator's 5 s)")
    a("--rtol", type=float, help="integration tolerance of every run (default: the "
      "simulator's 1e-7, docs/simulation.md)")
    a("--max-step", type=float, metavar="SECONDS", help="largest integration step of every run "
      "[s] (default: the simulator's 0.02)")
    a("--model", help="MJCF file (default: the packaged arm)")
    a("--quick", action="store_true", help=f"a small study: --iters {QUICK['iters']} --repeats "
      f"{QUICK['repeats']} --compare {QUICK['compare']} unless given")
    a("--human", metavar="CSV", help="recorded movements (trial,t,x,z; docs/costs.md): Table "
      "S1 and Fig. S2 then give each measure's error against them")
    a("--human-arm-length", type=float, metavar="L", help="the subjects' arm length [m] for "
      "--human (default: the model's)")
    a("--shard", metavar="I/N", help="run only shard I of N (0-based; every N-th run from I), "
      "no report: for a cluster, then --report-only")
    a("--list", action="store_true", help="list the runs with their state and exit")
    a("--report-only", action="store_true", help="make the report from finished runs, run "
      "nothing")
    a("--quiet", action="store_true", help="no progress output")
    return p


def _settings(args: argparse.Namespace):
    from .study import Settings

    quick = QUICK if args.quick else {}
    given = {"iters": args.iters, "n_init": args.init, "repeats": args.repeats,
             "compare": args.compare, "fixed_duration": args.fixed_duration,
             "point_height": args.point_height, "weight": args.weight,
             "constraint": args.constraint, "tol": args.tol, "beta": args.beta,
             "min_distance": args.min_distance, "ard": args.ard, "time_cap": args.time_cap,
             "rtol": args.rtol, "max_step": args.max_step,
             "model": args.model}
    kw = {k: v for k, v in given.items() if v is not None}
    for k, v in quick.items():
        kw.setdefault(k, v)
    return Settings(**kw)


def _shard(text: str | None, parser: argparse.ArgumentParser) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        parser.error(f"--shard must be I/N (two integers), got {text!r}")
    if not (n >= 1 and 0 <= i < n):
        parser.error(f"--shard I/N needs 0 <= I < N, got {text}")
    return i, n


def _reference(args: argparse.Namespace, model, parser: argparse.ArgumentParser):
    """Measures of the --human trials (or None)."""
    if args.human is None:
        return None
    from .analysis import load_trials_csv, measure

    L = args.human_arm_length if args.human_arm_length is not None else model.arm_length
    if not (math.isfinite(L) and L > 0):
        parser.error(f"--human-arm-length must be > 0 [m], got {L}")
    try:
        trials = load_trials_csv(args.human)
        return [measure(t, L, (0.0, 0.0)) for t in trials]
    except (OSError, ValueError) as exc:
        parser.error(f"--human: {exc}")


def _list(runs, states, out: Path) -> None:
    width = max(len(r.id) for r in runs)
    print(f"{len(runs)} runs in {out / 'runs'} (index, state, id, used by):")
    for k, r in enumerate(runs):
        print(f"{k:4d}  {states[r.id]:<8} {r.id:<{width}}  {', '.join(r.used_by)}")
    done = sum(s == "done" for s in states.values())
    print(f"{done} done, {sum(s == 'partial' for s in states.values())} partial, "
          f"{sum(s == 'missing' for s in states.values())} missing")


def main(argv: list[str] | None = None) -> int:
    """The command line (module docstring); returns the exit code."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
        if args.jobs < 1:
            parser.error(f"--jobs must be >= 1, got {args.jobs}")
        if args.report_only and (args.shard or args.list):
            parser.error("--report-only runs nothing: drop --shard / --list")
        shard = _shard(args.shard, parser)
        try:
            settings = _settings(args)
        except ValueError as exc:
            parser.error(str(exc))
        from .model import load_model

        try:
            model = load_model(settings.model)
        except (OSError, ValueError) as exc:
            parser.error(f"--model: {exc}")
        reference = _reference(args, model, parser)
    except SystemExit as exc:   # argparse: 2 on bad usage, 0 for --help
        return int(exc.code or 0)

    from . import study

    out = Path(args.out)
    if not args.list:
        from ._cli import unwritable_folder

        problem = unwritable_folder(out)
        if problem:
            print(f"error: --out: {problem}", file=sys.stderr)
            return EXIT_USAGE
    runs = study.plan(settings)
    selected = runs if shard is None else study.shard(runs, *shard)
    try:
        jobs, states = study.jobs(settings, out, selected, model)
    except study.StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.list:
        _list(selected, states, out)
        return EXIT_OK

    if not args.report_only and jobs:
        code = _run(jobs, states, args, settings, out)
        if code != EXIT_OK:
            return code
    elif not args.report_only:
        print(f"all {len(selected)} runs are done in {out / 'runs'}", file=sys.stderr)
    if shard is not None:
        print(f"shard {shard[0]}/{shard[1]} done ({len(selected)} runs); make the report with "
              f"python -m arm26.paper --out {out} --report-only (same settings)",
              file=sys.stderr)
        return EXIT_OK
    return _make_report(settings, out, model, reference, args)


def _run(jobs: list[dict], states: dict, args, settings, out: Path) -> int:
    from .run import EXIT_INTERRUPTED, ProgressDisplay, resume_hint, run_many

    (out / "runs").mkdir(parents=True, exist_ok=True)
    n_partial = sum(states[j["label"]] == "partial" for j in jobs)
    budget = settings.n_init + settings.iters
    print(f"{len(jobs)} run(s) to make in {out / 'runs'} ({n_partial} to continue), "
          f"{budget} episodes each, {min(args.jobs, len(jobs))} at a time", file=sys.stderr)
    display = ProgressDisplay(sys.stderr, enabled=not args.quiet, label="study",
                              n_runs=len(jobs))
    for i, _ in enumerate(jobs):
        display.runs[i] = (0, budget, math.inf, 0)
    t0 = time.perf_counter()
    try:
        rows, interrupted, failed = run_many(jobs, args.jobs, display)
    except KeyboardInterrupt:
        display.close()
        print("interrupted; run the same command again to continue", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(f"{len(rows)} run(s) made in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    for name, exc in failed:
        print(f"error: run {name} failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        hint = resume_hint(exc, command="the same command again")
        if hint:
            print(hint, file=sys.stderr)
    if interrupted:
        print("interrupted; finished runs are kept, unfinished ones continue when the same "
              "command runs again", file=sys.stderr)
        return 128 + getattr(interrupted[0], "signum", 2)
    return EXIT_FAILED if failed else EXIT_OK


def _make_report(settings, out: Path, model, reference, args) -> int:
    from . import study

    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            results = study.collect(settings, out, model)
    except study.StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    manifest = study.make_report(settings, out, results, reference,
                                 None if args.human is None else str(args.human))
    s6 = manifest["fig6"]
    print(f"report: {out / 'report.md'} ({len(manifest['figures'])} figures, Table S1, "
          f"study.json) in {time.perf_counter() - t0:.0f} s")
    print(f"Fig. 6: mean J_total BO {s6['mean_bo']:.4g} vs random testing "
          f"{s6['mean_random']:.4g}, t-test {study.p_text(s6['p'])} "
          f"({'significant' if s6['significant'] else 'not significant'} at {s6['alpha']:g})")
    s7 = manifest["fig7"]
    print(f"Fig. 7: final best J_total {s7['final_mean']:.4g} +- {s7['final_sd']:.3g} over "
          f"{s7['runs']} BO runs")
    for name, path in manifest["figures"].items():
        print(f"  {name:<24} {path}")
    return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    from ._cli import run as _run_cli

    _run_cli(main)
