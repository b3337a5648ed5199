"""python -m arm26.bench {sim,bo,record,statics,run,study} [options]: performance figures,
as ratios.

Every figure is measured in one process against a baseline run in the same process, because
these machines are shared and noisy:

* ``sim``: microseconds per step of bare ``mj_step`` on the same model (Euler: one dynamics
  evaluation and an integration; RK4: four), of :func:`arm26.simulate` (one episode) and of
  :func:`arm26.simulate_batch` (64 episodes, per episode), with the ratios. arm26's integrator
  is adaptive (docs/simulation.md), so its unit of work is one *evaluation* (MuJoCo position,
  velocity and acceleration stages plus the muscle kernel), the work of one Euler ``mj_step``;
  an accepted Dormand-Prince step costs six, an RK4 ``mj_step`` four. Targets (issue 2): one
  episode <= 2.5x and a batch of 64 <= 1.3x bare ``mj_step`` per evaluation (one episode:
  ``threads=1``, the sequential loop). Then the pipelined episode (``threads=2``: samples
  evaluated on a second thread) against the sequential one, wall time, interleaved repeats;
  ``--recording RUN.mcap --first N``: the same on the stimulations of a recorded run, with
  its settings (the machine's load average is printed: the second thread needs a free core).
* ``bo``: milliseconds per Bayesian-optimisation iteration against scikit-learn
  (arm26/bench_bo.py).
* ``record``: recording overhead and bytes per episode (arm26/bench_record.py).
* ``statics``: the rest-posture map against one episode's simulation (arm26/bench_statics.py).
* ``run``: ``python -m arm26.run --cost je`` against ``--constraint penalty``, alternated, and
  ``study``: ``python -m arm26.paper --jobs 2``, each timed as a child process, with a machine
  probe before and after (arm26/bench_run.py).
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import sys
import time

import numpy as np


def _bare_step_us(m, n_steps: int, repeat: int) -> float:
    import mujoco

    d = mujoco.MjData(m)
    best = np.inf
    for _ in range(repeat):
        mujoco.mj_resetDataKeyframe(m, d, 0) if m.nkey else mujoco.mj_resetData(m, d)
        t0 = time.perf_counter()
        for _ in range(n_steps):
            mujoco.mj_step(m, d)
        best = min(best, (time.perf_counter() - t0) / n_steps)
    return best * 1e6


def bench_sim(argv: list[str]) -> int:
    import mujoco

    import arm26

    ap = argparse.ArgumentParser(prog="python -m arm26.bench sim", description=__doc__)
    ap.add_argument("--model", help="arm MJCF (default: the packaged arm26.xml)")
    ap.add_argument("--episodes", type=int, default=64, help="batch size (default 64)")
    ap.add_argument("--duration", type=float, default=1.0, help="episode length [s]")
    ap.add_argument("--repeat", type=int, default=3, help="best of N timings (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--recording", metavar="RUN.mcap",
                    help="also time threads=2 against threads=1 on this run's stimulations")
    ap.add_argument("--first", type=int, default=60,
                    help="episodes of --recording to time (default 60)")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.duration <= 0 or args.repeat < 1 or args.first < 1:
        ap.error("--episodes, --duration, --repeat and --first must be positive")
    model = arm26.load_model(args.model)
    rng = np.random.default_rng(args.seed)
    U = rng.uniform(size=(args.episodes, model.n_muscles))
    arm26.simulate(model, U[0], duration=0.05)  # compile / load the kernels
    arm26.simulate_batch(model, U[:2], duration=0.05)

    from .bench_run import machine_probe

    rk4 = copy.copy(model.mj_model)
    rk4.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    bare_euler = machine_probe(model, args.repeat)
    bare_rk4 = _bare_step_us(rk4, 5000, args.repeat)

    single, evals, steps = np.inf, 0, 0
    n_single = min(8, args.episodes)
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        trs = [arm26.simulate(model, u, duration=args.duration, threads=1)
               for u in U[:n_single]]
        single = min(single, time.perf_counter() - t0)
    evals = sum(t.meta["evaluations"] for t in trs)
    steps = sum(t.meta["steps"] for t in trs)
    batch = {}
    for nthread in (0, 1):
        best = np.inf
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            btr = arm26.simulate_batch(model, U, duration=args.duration, nthread=nthread)
            best = min(best, time.perf_counter() - t0)
        batch[nthread] = (best, sum(t.meta["evaluations"] for t in btr))

    per_eval = single / evals * 1e6
    per_step = single / steps * 1e6
    print(f"arm26.bench sim  |  {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, "
          f"MuJoCo {mujoco.__version__}")
    print(f"model {model.path}; {args.duration:g} s episodes, u ~ U[0,1]^{model.n_muscles} "
          f"(seed {args.seed}); best of {args.repeat}")
    print(f"  evaluations per episode: {evals / n_single:.0f} "
          f"({steps / n_single:.0f} accepted steps)")
    print()
    print(f"  {'':44s} {'us':>9s} {'ratio':>8s} {'target':>8s}")
    print(f"  {'bare mj_step, Euler (1 evaluation)':44s} {bare_euler:9.2f} {1.0:8.2f}")
    print(f"  {'bare mj_step, RK4 (4 evaluations)':44s} {bare_rk4:9.2f} "
          f"{bare_rk4 / bare_euler:8.2f}")
    ok_single = per_eval / bare_euler <= 2.5
    print(f"  {'simulate, per evaluation':44s} {per_eval:9.2f} {per_eval / bare_euler:8.2f} "
          f"{'<= 2.5':>8s}  {'met' if ok_single else 'MISSED'}")
    print(f"  {'simulate, per accepted step (6 evaluations)':44s} {per_step:9.2f} "
          f"{per_step / bare_rk4:8.2f}  (vs RK4 mj_step)")
    ok_batch = True
    for nthread, (sec, n_eval) in batch.items():
        per = sec / n_eval * 1e6
        label = f"simulate_batch x{args.episodes}, nthread={nthread or 'all'}, per episode-eval"
        met = per / bare_euler <= 1.3
        default = nthread == 0  # simulate_batch's default
        ok_batch &= met if default else True
        print(f"  {label:44s} {per:9.2f} {per / bare_euler:8.2f} "
              f"{'<= 1.3' if default else '':>8s}  "
              f"{('met' if met else 'MISSED') if default else ''}")
    print(f"  simulated time per wall time: single {n_single * args.duration / single:.1f}x, "
          f"batch {args.episodes * args.duration / batch[0][0]:.1f}x real time")
    print()
    _print_pipelined(f"{n_single} x {args.duration:g} s episodes above",
                     *_pipelined_ratio(model, U[:n_single], dict(duration=args.duration),
                                       args.repeat))
    if args.recording:
        from .recording import read_run
        from .sim import recorded_settings

        run = read_run(args.recording)
        U_run = [np.asarray(ep["u"], dtype=float) for ep in run.episodes[:args.first]]
        kw = dict(recorded_settings(run.config.get("sim") or {}),
                  duration=run.config.get("duration"))
        _print_pipelined(f"first {len(U_run)} episodes of {os.path.basename(args.recording)}",
                         *_pipelined_ratio(model, U_run, kw, args.repeat))
    return 0 if (ok_single and ok_batch) else 1


def _pipelined_ratio(model, U, kw: dict, repeat: int) -> tuple:
    """Wall times of simulate(threads=1) and (threads=2) over the episodes U, interleaved
    (alternating which goes first, per episode and repeat): (t1, t2, share of the
    evaluations that are samples, load averages before and after, pipelined?)."""
    import arm26
    from arm26 import sim

    for threads in (1, 2):  # compile / load both paths' kernels first
        arm26.simulate(model, U[0], threads=threads, **kw)
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else None
    t = {1: 0.0, 2: 0.0}
    rows = evals = 0
    for r in range(repeat):
        for i, u in enumerate(U):
            for threads in ((1, 2) if (i + r) % 2 == 0 else (2, 1)):
                t0 = time.perf_counter()
                tr = arm26.simulate(model, u, threads=threads, **kw)
                t[threads] += time.perf_counter() - t0
                if threads == 1:
                    rows, evals = rows + tr.n, evals + tr.meta["evaluations"]
    load1 = os.getloadavg() if hasattr(os, "getloadavg") else None
    opts = sim.SimOptions(**{k: v for k, v in kw.items() if k != "duration"})
    n_rows = sim._Plan(model, kw.get("duration"), opts).n_rows
    return t[1], t[2], rows / evals, load0, load1, n_rows > sim.PIPELINE_MIN_ROWS


def _print_pipelined(label, t1, t2, share, load0, load1, pipelined) -> None:
    def fmt(load):
        return "n/a" if load is None else " ".join(f"{x:.2f}" for x in load)

    print(f"  simulate threads=2 (pipelined) / threads=1, {label}:")
    note = "" if pipelined else "  (episodes too short: not pipelined)"
    print(f"    wall time ratio {t2 / t1:.3f}  ({t1:.2f} s vs {t2:.2f} s; samples are "
          f"{100 * share:.0f}% of the evaluations, the bound is {1 - share:.2f}){note}")
    print(f"    load average before {fmt(load0)}, after {fmt(load1)}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    what, rest = argv[0], argv[1:]
    if what == "sim":
        return bench_sim(rest)
    if what == "bo":
        from .bench_bo import main as bo
        return bo(rest)
    if what == "record":
        from .bench_record import main as record
        return record(rest)
    if what == "statics":
        from .bench_statics import main as statics
        return statics(rest)
    if what in ("run", "study"):
        from . import bench_run
        try:
            return bench_run.bench_run(rest) if what == "run" else bench_run.bench_study(rest)
        except (KeyboardInterrupt, bench_run.Interrupted):
            print("interrupted: nothing measured", file=sys.stderr)
            return 130
        except RuntimeError as exc:                 # a command it timed failed
            print(f"error: {exc}", file=sys.stderr)
            return 1
    print(f"unknown benchmark {what!r}; choose sim, bo, record, statics, run or study",
          file=sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    from ._cli import run as _run_cli

    _run_cli(main)
