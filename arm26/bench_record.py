"""``python -m arm26.bench record``: what recording costs (docs/recording.md).

Two measurements, each in one process, recording on and off alternated:

* the run: ``--run ITERS`` (default 100; 0 skips it) runs the experiment of ``python -m
  arm26.run`` (GP-UCB, cost je, point-to-manifold, 10 initial points + ITERS) ``--run-repeat``
  times with recording and as often with a recorder that keeps the summaries but writes no
  episode, and reports what recording adds to the run time (wall and CPU time; medians over
  the repeats). This is the target of issue 5, "recording adds at most 10 % to the run time";
  ``--run 600`` is the default run of ``python -m arm26.run``.
* the simulation loop, the worst case (a run whose optimiser and costs took no time): simulates
  N episodes twice, once bare and once writing every episode to a run file, alternating the two
  passes ``--repeat`` times after one untimed pair (first touches of memory), and reports
  the extra CPU time of this process in the recording pass as a fraction of the bare pass
  (median over the repeats; CPU time is less disturbed by other processes on a shared
  machine), the same in wall time, and the time spent inside ``RunWriter.write_episode``;
* bytes per episode, split into the trajectory chunk, the viewing channels and the summary
  (each with its message indexes), per second of movement, and the projected size of a
  600-episode run file; the trajectory message of a "viewing" file (q, qd, qdd, hand,
  hand_vel, tau, u at every sample, the muscle arrays at 100 Hz to VIEW_PRECISION) and what
  ``--muscle-series exact`` adds (all six muscle arrays exactly), and the viewing chunk split
  into /arm26/state, /tf, /arm26/scene and message indexes.

The stimulations: ``--mix random`` (default) draws u uniformly from [0, 1]^6; ``--mix
optimiser`` takes the u sequence a GP-UCB optimiser (optim.BayesianOptimizer, cost je, the
point-to-manifold task) asks for, computed once before the timed passes. ``--duration`` fixes
the episode length (default: free duration, until the hand is at rest or the 5 s cap).
``--muscle-series`` picks where the file keeps the muscle arrays (default ``viewing``).

Targets (issues 5, 13): a 600-episode file of at most 60 MB; recording adds at most 10 % to the run
time (checked on the run measurement, or on the simulation loop with ``--run 0``). ``--check``
exits 1 when a target is missed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

#: Targets of issue 5.
TARGET_MB_600 = 60.0          # issue 13: the default run (610 episodes) at most 60 MB
TARGET_OVERHEAD = 0.10


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m arm26.bench record",
                                description="Recording overhead and run-file size.")
    p.add_argument("--episodes", type=int, default=50,
                   help="episodes per pass of the simulation loop (default 50)")
    p.add_argument("--repeat", type=int, default=5,
                   help="bare/recording pass pairs of the simulation loop (default 5)")
    p.add_argument("--run", type=int, default=100, metavar="ITERS",
                   help="BO iterations of the run measurement (default 100; 600 is the "
                        "default run; 0: skip it)")
    p.add_argument("--run-repeat", type=int, default=1,
                   help="run pairs, with and without recording (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the stimulations")
    p.add_argument("--mix", choices=("random", "optimiser"), default="random",
                   help="stimulations: uniform random, or those a BO run asks for")
    p.add_argument("--duration", type=float, default=None,
                   help="fixed episode duration [s] (default: free duration)")
    p.add_argument("--model", default=None, help="MJCF file (default: the packaged arm)")
    p.add_argument("--dir", default=None, help="where to write the scratch run files "
                   "(default: a temporary directory; the file system matters for fsync)")
    p.add_argument("--no-fsync", action="store_true",
                   help="do not sync the file to disk (default: at most once a second)")
    p.add_argument("--muscle-series", choices=("viewing", "exact"), default="viewing",
                   help="RunWriter's muscle_series (default viewing)")
    p.add_argument("--check", action="store_true", help="exit 1 if a target is missed")
    return p


def _optimiser_stimulations(arm26, model, n: int, seed: int, duration) -> np.ndarray:
    """The first n stimulations GP-UCB asks for (cost je, point-to-manifold task)."""
    from arm26 import costs, tasks
    from optim.bo import BayesianOptimizer

    task = tasks.PointToManifold.for_model(model)
    opt = BayesianOptimizer(np.array([[0.0, 1.0]] * model.n_muscles), seed=seed)
    out = []
    for _ in range(n):
        u = opt.ask()
        traj = arm26.simulate(model, u, duration=duration)
        try:
            J = costs.total("je", traj, task)
        except ValueError:            # too short for the derivative stencils
            J = float("nan")
        opt.tell(u, J)
        out.append(u)
    return np.array(out)


def _measure_runs(model, iters: int, repeat: int, seed: int, scratch: Path) -> dict:
    """Wall and CPU seconds of ``repeat`` runs of the experiment with recording and as many
    without (alternating which goes first), and the time the recorded runs spent recording:
    ``record`` (wall, in write_episode) and ``rec_cpu`` (CPU of the thread in write_episode
    and of the background syncs). Both from the start of the run to the closed file; the
    result a run builds afterwards from its file (which reads it back) is left out of both."""
    from unittest import mock

    from . import experiment
    from .recording import RunWriter
    from .recording import writer as recw

    spent = [0.0]

    def timed(f):
        def call(*a, **k):
            c = time.thread_time()
            try:
                return f(*a, **k)
            finally:
                spent[0] += time.thread_time() - c
        return call

    class SummariesOnly(RunWriter):
        """Keeps the episode summaries, as the run loop reads them, but writes no episode."""

        def write_episode(self, index, traj, summary):
            s = self._complete_summary(index, traj, summary)
            self._after_episode(s)
            return s

    out: dict[str, list[float]] = {"wall_on": [], "cpu_on": [], "wall_off": [], "cpu_off": [],
                                   "record": [], "rec_cpu": []}
    for r in range(repeat):
        for on in ((True, False) if r % 2 == 0 else (False, True)):
            print(f"  ... run {r + 1}/{repeat} {'with' if on else 'without'} recording "
                  f"(10 + {iters} episodes)", flush=True)
            path = scratch / f"run_{r}_{int(on)}.mcap"
            with contextlib.ExitStack() as stack:
                if not on:
                    stack.enter_context(mock.patch.object(experiment, "RunWriter",
                                                          SummariesOnly))
                else:
                    spent[0] = 0.0
                    stack.enter_context(mock.patch.object(
                        RunWriter, "write_episode", timed(RunWriter.write_episode)))
                    stack.enter_context(mock.patch.object(recw, "_fdatasync",
                                                          timed(recw._fdatasync)))
                stack.enter_context(mock.patch.object(
                    experiment, "_result", lambda *a: SimpleNamespace(timings=a[5])))
                t0, c0 = time.perf_counter(), time.process_time()
                res = experiment.run_experiment(model, cost="je", iters=iters, seed=seed,
                                                path=path)
            key = "on" if on else "off"
            out[f"wall_{key}"].append(time.perf_counter() - t0)
            out[f"cpu_{key}"].append(time.process_time() - c0)
            if on:
                out["record"].append(res.timings["record"])
                out["rec_cpu"].append(spent[0])
            path.unlink()
    return out


def file_breakdown(path: Path) -> dict[str, int]:
    """Bytes of the file by part: header (everything before the first episode), trajectory,
    viewing and summary chunks (each with its chunk record and message indexes), the closing
    summary section, and in it ``chunk_indexes``, the chunk index records (one per chunk: they
    grow with the episodes)."""
    from mcap.data_stream import RecordBuilder
    from mcap.reader import make_reader

    from .recording import TOPIC_EPISODE, TOPIC_TRAJECTORY

    size = os.path.getsize(path)
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    topic = {cid: c.topic for cid, c in s.channels.items()}
    parts = {"header": 0, "trajectory": 0, "viewing": 0, "summary": 0, "run": 0, "closing": 0}
    ends = []
    for ci in s.chunk_indexes:
        topics = {topic[c] for c in ci.message_index_offsets}
        n = ci.chunk_length + ci.message_index_length
        key = ("trajectory" if TOPIC_TRAJECTORY in topics else
               "summary" if TOPIC_EPISODE in topics else
               "run" if topics == {"/arm26/run"} else "viewing")
        parts[key] += n
        ends.append(ci.chunk_start_offset + n)
    first = min(ci.chunk_start_offset for ci in s.chunk_indexes
                if {topic[c] for c in ci.message_index_offsets} != {"/arm26/run"})
    run_chunk = parts.pop("run")
    parts["header"] = first                    # magic, header, metadata, model, schemas, run
    parts["closing"] = size - max(ends)
    rb = RecordBuilder()
    for ci in s.chunk_indexes:
        ci.write(rb)
    parts["chunk_indexes"] = len(rb.end())
    assert run_chunk <= first
    return parts


def block_sizes(trajs, model) -> dict[str, float]:
    """Mean compressed bytes per episode of the trajectory message's parts, as RunWriter
    encodes them (pcodec, then the chunk's zstd): ``full`` the message of a "viewing" file,
    ``muscle`` what the exact 100 Hz muscle arrays add; and of the viewing chunk:
    ``state``, ``tf``, ``scene`` (each compressed alone, with their record headers) and
    ``index`` (their message indexes, 16 bytes per message)."""
    import zstandard

    from .recording import codec, predict, viewing

    compress = zstandard.compress                 # as mcap's Writer compresses a chunk
    consts, viewer = predict.constants(model), viewing.Viewer(model)
    out = dict.fromkeys(("full", "muscle", "state", "tf", "scene", "index"), 0.0)
    for k, traj in enumerate(trajs):
        sizes = {mode: len(compress(codec.encode_trajectory(
            traj, k, consts, muscle_series=mode))) for mode in ("viewing", "exact")}
        out["full"] += sizes["viewing"]
        out["muscle"] += sizes["exact"] - sizes["viewing"]
        messages = viewer.messages(traj, k, 0)
        for key, topic in (("state", "/arm26/state"), ("tf", "/tf"), ("scene", "/arm26/scene")):
            out[key] += len(compress(b"".join(b"\0" * 31 + m for t, _, m in messages
                                              if t == topic)))
        out["index"] += 16 * len(messages)
    return {key: v / max(len(trajs), 1) for key, v in out.items()}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print the figures; return the exit code."""
    args = _parser().parse_args(argv)
    if args.episodes < 1 or args.repeat < 1 or args.run_repeat < 1 or args.run < 0:
        print("error: --episodes, --repeat and --run-repeat must be at least 1, --run at "
              "least 0", file=sys.stderr)
        return 2
    import arm26
    from arm26.recording import RunWriter, read_run

    model = arm26.load_model(args.model)
    if args.mix == "optimiser":
        U = _optimiser_stimulations(arm26, model, args.episodes, args.seed, args.duration)
    else:
        U = np.random.default_rng(args.seed).uniform(0.0, 1.0,
                                                     size=(args.episodes, model.n_muscles))
    config = {"bench": "record", "seed": args.seed, "episodes": args.episodes,
              "mix": args.mix}

    def sim(u):
        return arm26.simulate(model, u, duration=args.duration)

    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        scratch = Path(tmp)
        # warm-up: compile the simulator's and the recorder's kernels
        traj = sim(U[0])
        with RunWriter(scratch / "warmup.mcap", config, model,
                       muscle_series=args.muscle_series) as w:
            w.write_episode(0, traj, {"J_total": 0.0})
        read_run(scratch / "warmup.mcap").trajectory(0)

        bare, recorded, writing, cpu_bare, cpu_rec, cpu_writing = [], [], [], [], [], []
        path = scratch / "run.mcap"
        for r in range(-1, args.repeat):         # r = -1: an untimed pair (first touches)
            t0, c0 = time.perf_counter(), time.process_time()
            for u in U:
                sim(u)
            t_bare, c_bare = time.perf_counter() - t0, time.process_time() - c0

            t_write = c_write = 0.0
            t0, c0 = time.perf_counter(), time.process_time()
            with RunWriter(path, config, model, overwrite=True, fsync=not args.no_fsync,
                           muscle_series=args.muscle_series) as w:
                for k, u in enumerate(U):
                    traj = sim(u)
                    t1, c1 = time.perf_counter(), time.thread_time()
                    w.write_episode(k, traj, {"J_total": float(k), "costs": {"dummy": 0.0}})
                    t_write += time.perf_counter() - t1
                    c_write += time.thread_time() - c1
            if r >= 0:
                recorded.append(time.perf_counter() - t0)
                cpu_rec.append(time.process_time() - c0)
                bare.append(t_bare)
                cpu_bare.append(c_bare)
                writing.append(t_write)
                cpu_writing.append(c_write)
        # the file (every pass writes the same one) and the trajectories, untimed
        size = os.path.getsize(path)
        parts = file_breakdown(path)
        run = read_run(path)
        n_samples = [e["n_samples"] for e in run.episodes]
        t0 = time.perf_counter()
        for i in range(len(run)):
            run.trajectory(i)
        t_read = (time.perf_counter() - t0) / len(run)
        blocks = block_sizes([sim(u) for u in U], model)
        runs = _measure_runs(model, args.run, args.run_repeat, args.seed, scratch) \
            if args.run else None

    n_ep = args.episodes
    t_bare = statistics.median(bare)
    t_rec = statistics.median(recorded)
    t_w = statistics.median(writing)
    c_w = statistics.median(cpu_writing)
    wall_overhead = (t_rec - t_bare) / t_bare
    # CPU time of this process: what recording costs, less the noise of other processes
    overhead = statistics.median((c - b) / b for b, c in zip(cpu_bare, cpu_rec, strict=True))
    fixed = parts["header"] + parts["closing"] - parts["chunk_indexes"]   # per run
    per_ep = (size - fixed) / n_ep             # with the episode's chunk indexes
    seconds = float(np.mean(n_samples)) * traj.sample_dt
    mb_600 = (fixed + 600 * per_ep) / 1e6
    per_s = per_ep / seconds
    dur = f"{args.duration:g} s fixed" if args.duration else "free duration"
    print(f"recording benchmark: {n_ep} episodes x {args.repeat} repeats, {args.mix} "
          f"stimulations, {dur}, model {model.path or '<string>'}, "
          f"fsync {'off' if args.no_fsync else 'on'}, muscle_series {args.muscle_series}")
    print(f"  episode length           {np.mean(n_samples):8.0f} samples "
          f"(mean; {seconds:.2f} s at {1 / traj.sample_dt:.0f} Hz)")
    print(f"  simulate, bare           {1e3 * t_bare / n_ep:8.2f} ms/episode")
    print(f"  simulate + record        {1e3 * t_rec / n_ep:8.2f} ms/episode "
          f"(CPU: bare {1e3 * statistics.median(cpu_bare) / n_ep:.2f}, recording "
          f"{1e3 * statistics.median(cpu_rec) / n_ep:.2f})")
    print(f"  inside write_episode     {1e3 * t_w / n_ep:8.2f} ms/episode "
          f"({t_w / t_bare:.1%} of bare; CPU of the calling thread {1e3 * c_w / n_ep:.2f} ms)")
    print(f"  run.trajectory(i)        {1e3 * t_read:8.2f} ms/episode (reading back)")
    print(f"  overhead, wall time      {wall_overhead:8.1%}")
    if runs is None:
        mark = "ok" if overhead <= TARGET_OVERHEAD else "MISSED"
        print(f"  overhead, CPU time       {overhead:8.1%}   target <= {TARGET_OVERHEAD:.0%}: "
              f"{mark}")
    else:
        print(f"  overhead, CPU time       {overhead:8.1%}   (the worst case: no optimiser)")
        med = {k: statistics.median(v) for k, v in runs.items()}
        run_wall = (med["wall_on"] - med["wall_off"]) / med["wall_off"]
        overhead = (med["cpu_on"] - med["cpu_off"]) / med["cpu_off"]
        mark = "ok" if overhead <= TARGET_OVERHEAD else "MISSED"
        print(f"  the run: python -m arm26.run --cost je --iters {args.run} (10 + {args.run} "
              f"episodes; {args.run_repeat} pair(s), medians)")
        print(f"    without recording      {med['wall_off']:8.2f} s  (CPU {med['cpu_off']:.2f} s;"
              " the summaries kept, no episode written)")
        print(f"    with recording         {med['wall_on']:8.2f} s  (CPU {med['cpu_on']:.2f} s; "
              f"in write_episode {med['record']:.2f} s)")
        print(f"    overhead, wall time    {run_wall:8.1%}")
        print(f"    overhead, CPU time     {overhead:8.1%}   target <= {TARGET_OVERHEAD:.0%}: "
              f"{mark}")
        direct = statistics.median(r / (c - r) for r, c in zip(runs["rec_cpu"], runs["cpu_on"],
                                                               strict=True))
        print(f"    recording's own CPU    {direct:8.1%}   (in write_episode and the background "
              f"syncs, {med['rec_cpu']:.2f} s, against the rest of the same run: load-proof)")
    print(f"  bytes per episode        {per_ep / 1e3:8.1f} kB  ({per_s / 1e3:.1f} kB per second "
          "of movement)")
    for key in ("trajectory", "viewing", "summary"):
        print(f"    {key:<22} {parts[key] / n_ep / 1e3:8.1f} kB")
        if key == "trajectory":
            print(f"      viewing file         {blocks['full'] / 1e3:8.1f} kB  (q qd qdd hand "
                  "hand_vel tau u; muscles to VIEW_PRECISION, 100 Hz)")
            print(f"      exact file, more     {blocks['muscle'] / 1e3:8.1f} kB  "
                  f"({'stored' if args.muscle_series == 'exact' else 'not stored'}: "
                  "muscle_series exact)")
        if key == "viewing":
            for sub, what in (("state", "/arm26/state, 50 Hz"), ("tf", "/tf, 25 Hz"),
                              ("scene", "/arm26/scene"), ("index", "message indexes")):
                print(f"      {sub:<20} {blocks[sub] / 1e3:8.1f} kB  ({what})")
    print(f"    chunk indexes          {parts['chunk_indexes'] / n_ep / 1e3:8.1f} kB  (in the "
          "closing summary section)")
    print(f"  file header + closing    {fixed / 1e3:8.1f} kB  (per run)")
    mark_size = "ok" if mb_600 <= TARGET_MB_600 else "MISSED"
    print(f"  600-episode run file     {mb_600:8.1f} MB   target <= {TARGET_MB_600:.0f} MB: "
          f"{mark_size}")
    if mb_600 > TARGET_MB_600:
        limit = (TARGET_MB_600 * 1e6 - fixed) / 600 / per_s
        print(f"    ({mb_600 / TARGET_MB_600:.2f} x the target; it holds for episodes "
              f"averaging up to ~{limit:.1f} s)")
    if args.check and (overhead > TARGET_OVERHEAD or mb_600 > TARGET_MB_600):
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
