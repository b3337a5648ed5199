"""``python -m arm26.bench run`` and ``python -m arm26.bench study``: the wall time of the main
job and of the whole study, the commands themselves (issue 11, item 5).

Each command is run as a child process, exactly as a user types it, and timed from outside
(wall time, and the CPU time of the child and its workers). Its phases (simulation, optimiser,
recording, costs) come from the JSON the run writes (``timings``).

* ``run``: ``python -m arm26.run --cost je`` (the task-mode default) against the baseline
  ``--constraint penalty`` (the literal eq. 7: same simulator, budget and recorder, no
  constrained ask), alternated ``--repeat`` times (which goes first alternates too), so that a
  change of the machine's speed during the measurement falls on both. Reported: every run, the
  medians, and the median of the per-repeat ratios task / penalty. Target: the median task-mode
  run at most 60 s, checked only for the default budget.
* ``study``: ``python -m arm26.paper --jobs 2`` (task mode; ``--quick`` or the budget options
  for a smaller one; ``--constraint penalty`` for the literal study) into ``--out`` (default: a
  temporary folder, removed afterwards; the full study writes ~2.5 GB). Reported: the wall time,
  the sum of its runs' own times and their ratio, ``jobs x wall / sum`` (1.0: no core idle;
  what the scheduling of the runs over the jobs loses). Target: the full task-mode study at most
  20 min with ``--jobs 2``.

Both print a machine probe before and after, the time of a bare MuJoCo Euler ``mj_step`` on the
arm (``bench sim``'s baseline), and the wall time in units of it (millions of bare steps): this
shared virtual machine's speed changed by up to ~1.4x within an evening (docs/run.md). The
probe documents a sitting's single-core speed; it cannot see contention that comes and goes
during a run, so the ratio against the baseline timed in the same sitting is the figure to
compare between sittings.

A study has no baseline in the same sitting (it takes 25 min), so ``study --baseline OLD``
compares it run by run with an earlier study's folder instead (``--existing NEW``: two finished
studies, nothing run). The runs are deterministic, so a run whose best J and episode count
match made the same work: where every phase took the same factor longer, the machine was
slower (on 2026-12-18 the probe read the same before and after a study whose runs took a
median 1.10x as long); a phase apart from the others is the code.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

#: Targets of issue 11, item 5 [s].
TARGET_RUN = 60.0
TARGET_STUDY = 20 * 60.0
PHASES = ("simulate", "optimizer", "record", "cost")


def machine_probe(model=None, repeat: int = 3, steps: int = 20000) -> float:
    """Microseconds of one bare Euler ``mj_step`` of ``model`` (default: the packaged arm),
    best of ``repeat``: ``bench sim``'s baseline."""
    import mujoco

    import arm26

    from .bench import _bare_step_us

    m = copy.copy((model or arm26.load_model()).mj_model)
    m.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    return _bare_step_us(m, steps, repeat)


def _cpu_children() -> float | None:
    try:
        import resource
    except ImportError:                       # not on this platform
        return None
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


class Interrupted(RuntimeError):
    """The timed command was interrupted (Ctrl-C: its exit code 130)."""


def timed_command(argv: Sequence[str], *, show_progress: bool = False) -> dict:
    """Run ``python -m <argv>`` in a child process: {"wall", "cpu" (None if unknown),
    "stdout"}. ``show_progress``: its stderr goes to this terminal. RuntimeError with the end of
    its error output if it fails."""
    cpu0, t0 = _cpu_children(), time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", *argv], text=True, stdin=subprocess.DEVNULL,
                          stdout=subprocess.PIPE,
                          stderr=None if show_progress else subprocess.PIPE)
    wall, cpu1 = time.perf_counter() - t0, _cpu_children()
    if proc.returncode in (130, -2):                  # Ctrl-C reached the child too
        raise Interrupted(f"python -m {' '.join(argv)} was interrupted")
    if proc.returncode != 0:
        tail = "\n".join((proc.stderr or proc.stdout or "").strip().splitlines()[-15:])
        raise RuntimeError(f"python -m {' '.join(argv)} exited with {proc.returncode}"
                           + (f":\n{tail}" if tail else ""))
    return {"wall": wall, "cpu": None if cpu0 is None else cpu1 - cpu0, "stdout": proc.stdout}


def target_line(value: float, target: float, unit: str, checked: bool, why: str) -> tuple[str,
                                                                                        bool]:
    """(the report's target line, met); a target that does not apply counts as met."""
    if not checked:
        return f"  target <= {target:g} {unit}: applies to {why}, not checked", True
    met = value <= target
    return f"  target <= {target:g} {unit}: {'met' if met else 'MISSED'}", met


def run_summary(out: Path) -> dict:
    """The timings, best J_total and counts of the one run JSON in ``out``."""
    found = sorted(out.glob("*.json"))
    if len(found) != 1:
        raise RuntimeError(f"{out}: expected one run JSON, found {len(found)}")
    d = json.loads(found[0].read_text())
    return {**{k: float(d["timings"].get(k, 0.0)) for k in (*PHASES, "total")},
            "best_J": float(d["best"]["J_total"]), "episodes": int(d["n_episodes"]),
            "missed": int(d.get("n_missed") or 0)}


def _header(name: str) -> str:
    import mujoco

    load = " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    return (f"arm26.bench {name}  |  {platform.processor() or platform.machine()}, "
            f"{os.cpu_count()} cores, Python {platform.python_version()}, MuJoCo "
            f"{mujoco.__version__}; load average {load}")


def _probe_line(before: float, after: float) -> str:
    return (f"machine probe (bare Euler mj_step of the arm): {before:.2f} us before, "
            f"{after:.2f} us after ({after / before:.2f}x)")


def _run_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m arm26.bench run",
                                description="Wall time of python -m arm26.run --cost je "
                                            "against --constraint penalty, alternated.")
    p.add_argument("--cost", default="je", help="cost key (default je)")
    p.add_argument("--repeat", type=int, default=2,
                   help="pairs of runs, task mode and baseline (default 2)")
    p.add_argument("--no-baseline", action="store_true",
                   help="time the task-mode run only (no ratio)")
    p.add_argument("--iters", type=int, help="BO iterations (default: the run's, 600)")
    p.add_argument("--init", type=int, help="initial design (default: the run's, 10)")
    p.add_argument("--check", action="store_true", help="exit 1 if the target is missed")
    return p


def bench_run(argv: list[str]) -> int:
    p = _run_parser()
    args = p.parse_args(argv)
    if args.repeat < 1 or (args.iters is not None and args.iters < 0) or (
            args.init is not None and args.init < 1):
        p.error("--repeat and --init must be >= 1, --iters >= 0")
    budget = [x for k, v in (("--iters", args.iters), ("--init", args.init)) if v is not None
              for x in (k, str(v))]
    default_run = not budget and args.cost == "je"
    modes = ["task"] if args.no_baseline else ["task", "penalty"]
    print(_header("run"))
    print(f"python -m arm26.run --cost {args.cost} {' '.join(budget)}".rstrip()
          + ("" if args.no_baseline else ", and the same with --constraint penalty")
          + f"; {args.repeat} repeat(s), alternated")
    before = machine_probe()
    print(f"machine probe (bare Euler mj_step of the arm): {before:.2f} us")
    print()
    print(f"  {'run':18s} {'wall s':>7s} {'cpu s':>7s} {'sim s':>7s} {'opt s':>7s} "
          f"{'rec s':>7s} {'cost s':>7s} {'best J_total':>13s} {'missed':>6s}", flush=True)
    rows: list[tuple[str, int, dict]] = []
    with tempfile.TemporaryDirectory(prefix="arm26-bench-run-") as scratch:
        for r in range(args.repeat):
            for mode in modes if r % 2 == 0 else modes[::-1]:   # each row as its run ends
                out = Path(scratch) / f"{mode}{r}"
                t = timed_command(["arm26.run", "--cost", args.cost, "--constraint", mode,
                                   *budget, "--out", str(out), "--quiet"])
                t.update(run_summary(out))
                shutil.rmtree(out)
                rows.append((mode, r, t))
                cpu = "n/a" if t["cpu"] is None else f"{t['cpu']:.1f}"
                print(f"  {mode + ' #' + str(r + 1):18s} {t['wall']:7.1f} {cpu:>7s} "
                      + " ".join(f"{t[k]:7.1f}" for k in PHASES)
                      + f" {t['best_J']:13.6g} {t['missed']:6d}", flush=True)
    after = machine_probe()
    print()
    print(_probe_line(before, after))
    task = [t["wall"] for mode, _, t in rows if mode == "task"]
    median = statistics.median(task)
    print()
    print(f"  task mode, median wall time: {median:.1f} s "
          f"({median / before:.2f} M bare steps at the first probe)")
    if not args.no_baseline:
        by = {(mode, r): t["wall"] for mode, r, t in rows}
        ratios = [by["task", r] / by["penalty", r] for r in range(args.repeat)]
        print(f"  task / penalty, per repeat: {', '.join(f'{x:.2f}' for x in ratios)}; "
              f"median {statistics.median(ratios):.2f}x")
    line, met = target_line(median, TARGET_RUN, "s", default_run,
                            "the default run (cost je, the default budget)")
    print(line)
    return 1 if args.check and not met else 0


def study_summary(runs: Path) -> dict:
    """Sum, largest and count of the runs' own times (``timings.total``) in ``runs/``."""
    totals = []
    for f in sorted(runs.glob("*.json")):
        t = json.loads(f.read_text()).get("timings", {}).get("total")
        if t is not None:
            totals.append(float(t))
    if not totals:
        raise RuntimeError(f"{runs}: no run JSON with timings")
    return {"n": len(totals), "sum": sum(totals), "max": max(totals), "min": min(totals)}


def compare_studies(new_runs: Path, old_runs: Path) -> dict:
    """Run-by-run comparison of two studies' ``runs/`` folders (run JSONs of the same name).

    Returns ``n`` (runs in both), ``same`` (how many made the same work: equal best J_total
    and episode count), the median ratio new / old of each phase and of the total over those
    ``same`` runs (all runs if none is), the total ratio's range, the ids of the runs whose
    results differ, and every run's ratios (``runs``: {id: {phase: ratio}}).
    """
    pairs = []
    for f in sorted(new_runs.glob("*.json")):
        g = old_runs / f.name
        if not g.is_file():
            continue
        a, b = json.loads(f.read_text()), json.loads(g.read_text())
        if "timings" not in a or "timings" not in b:
            continue
        same = ((a.get("best") or {}).get("J_total") == (b.get("best") or {}).get("J_total")
                and a.get("n_episodes") == b.get("n_episodes"))
        pairs.append((f.stem, same, a["timings"], b["timings"]))
    if not pairs:
        raise RuntimeError(f"{new_runs} and {old_runs}: no run in both")
    per_run = {name: {k: new[k] / old[k] for k in ("total", *PHASES)
                      if old.get(k) and new.get(k) is not None}
               for name, _, new, old in pairs}
    used = [per_run[name] for name, same, _, _ in pairs if same] or list(per_run.values())

    def median(key: str) -> float | None:
        r = [run[key] for run in used if key in run]
        return statistics.median(r) if r else None

    totals = [run["total"] for run in used]  # every run JSON's timings have a total
    return {"n": len(pairs), "same": sum(p[1] for p in pairs),
            "ratio": {k: median(k) for k in ("total", *PHASES)},
            "range": (min(totals), max(totals)),
            "differ": [p[0] for p in pairs if not p[1]], "runs": per_run}


def _comparison_lines(c: dict, old: Path) -> list[str]:
    r = c["ratio"]
    phases = ", ".join(f"{name} {r[k]:.2f}x" for k, name in zip(
        PHASES, ("simulation", "optimiser", "recording", "costs"), strict=True)
        if r[k] is not None)
    basis = (f"the {c['same']} runs with the same results" if c["same"] else
             "all runs (no run has the same results: not the same work)")
    lines = [f"against the baseline {old}: {c['n']} runs in both, {c['same']} with the same "
             "best J and episodes",
             f"  run time / baseline over {basis}: median {r['total']:.2f}x "
             f"({c['range'][0]:.2f}-{c['range'][1]:.2f}x); {phases}",
             "  (the same factor in every phase: the machine; one phase apart: the code)"]
    if c["differ"]:
        shown = ", ".join(c["differ"][:5]) + (" ..." if len(c["differ"]) > 5 else "")
        lines.append(f"  results differ in {len(c['differ'])}: {shown}")
    return lines


def _study_folder(p: argparse.ArgumentParser, path: str, what: str) -> Path:
    runs = Path(path) / "runs"
    if not runs.is_dir():
        p.error(f"{what} {path}: no runs/ folder (a study's --out)")
    return Path(path)


def _option(argv: Sequence[str], name: str) -> str | None:
    """The value given to ``name`` in ``argv`` (``name V`` or ``name=V``; the last wins)."""
    value = None
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif a.startswith(name + "="):
            value = a.split("=", 1)[1]
    return value


def _study_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m arm26.bench study",
                                description="Wall time of python -m arm26.paper --jobs 2.",
                                epilog="Every other option goes to python -m arm26.paper "
                                       "(--quick, --iters N, --constraint penalty, ...).")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (default 2)")
    p.add_argument("--out", help="study folder, kept (default: a temporary one, removed)")
    p.add_argument("--check", action="store_true", help="exit 1 if the target is missed")
    p.add_argument("--baseline", metavar="OLD", help="an earlier study's folder: compare the "
                   "runs' times with its runs, run by run (same results: same work)")
    p.add_argument("--existing", metavar="NEW", help="with --baseline: compare this finished "
                   "study's folder instead of making one")
    return p


def bench_study(argv: list[str]) -> int:
    """``argv``: the options above; every other option goes to ``python -m arm26.paper``."""
    p = _study_parser()
    args, paper_args = p.parse_known_args(argv)
    if args.jobs < 1:
        p.error("--jobs must be >= 1")
    if "--report-only" in paper_args or "--shard" in paper_args or "--list" in paper_args:
        p.error("--report-only, --shard and --list make no study to time")
    old = None if args.baseline is None else _study_folder(p, args.baseline, "--baseline")
    if args.existing is not None:
        if old is None:
            p.error("--existing compares with --baseline OLD: give both")
        new = _study_folder(p, args.existing, "--existing")
        print("\n".join(_comparison_lines(compare_studies(new / "runs", old / "runs"), old)))
        return 0
    budget = {"--quick", "--iters", "--init", "--repeats", "--compare", "--time-cap",
              "--fixed-duration"}
    full = (not budget & {a.split("=")[0] for a in paper_args}
            and _option(paper_args, "--constraint") in (None, "task"))
    print(_header("study"))
    with tempfile.TemporaryDirectory(prefix="arm26-bench-study-") as scratch:
        out = Path(args.out) if args.out else Path(scratch) / "study"
        if out.exists() and any(out.iterdir()):
            p.error(f"--out {out} is not empty: the study would continue, not be timed")
        cmd = ["arm26.paper", "--out", str(out), "--jobs", str(args.jobs), *paper_args]
        print(f"python -m {' '.join(cmd)}", flush=True)
        before = machine_probe()
        try:
            t = timed_command(cmd, show_progress=True)
        except Interrupted:
            if args.out:                               # the runs made so far are kept there
                print(f"interrupted: continue the study (untimed) with python -m arm26.paper "
                      f"--out {out} --jobs {args.jobs} {' '.join(paper_args)}".rstrip(),
                      file=sys.stderr)
            raise
        after = machine_probe()
        s = study_summary(out / "runs")
        compared = None if old is None else compare_studies(out / "runs", old / "runs")
    if args.out:                                   # its summary and the files it wrote
        print(t["stdout"], end="")
    print()
    print(_probe_line(before, after))
    cpu = "" if t["cpu"] is None else f", {t['cpu']:.0f} s of CPU"
    print(f"  study: {t['wall']:.0f} s wall ({t['wall'] / 60:.1f} min{cpu}; "
          f"{t['wall'] / before:.1f} M bare steps at the first probe)")
    print(f"  its {s['n']} runs: {s['sum']:.0f} s in all, {s['min']:.1f}-{s['max']:.1f} s each "
          f"(mean {s['sum'] / s['n']:.1f} s)")
    print(f"  jobs x wall / sum of the runs: {args.jobs * t['wall'] / s['sum']:.2f} "
          "(1.00: no core idle; above: start-up, report and an idle core at the end)")
    if compared is not None:
        print("\n".join(_comparison_lines(compared, old)))
    line, met = target_line(t["wall"] / 60, TARGET_STUDY / 60, "min", full and args.jobs == 2,
                            "the full task-mode study with --jobs 2")
    print(line)
    return 1 if args.check and not met else 0
