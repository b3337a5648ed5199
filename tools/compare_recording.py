"""Side by side: the format-3 recorder (tools/recording_v3_baseline.py, before issue 13) and the
package arm26.recording (format arm26.run/4), on the same episodes, in one process.

    python tools/compare_recording.py RUN.mcap [--episodes N] [--fixed-episodes M]

RUN.mcap is a run file of ``python -m arm26.run --cost je`` (the default run, 610 episodes).
Its episodes are re-simulated at full resolution (``run.trajectory(i, full=True)``: bit for bit
what the run simulated) and recorded again by both recorders, with the run's own summaries;
``--episodes N`` takes the first N and projects the file to the run's length (per-episode
bytes times the episodes, plus the fixed part). The second set: M random stimulations (seed 0)
simulated for a fixed 1 s. Per recorder: file size, CPU time of ``write_episode`` per episode,
CPU time to read the file back (``read_run`` and every ``trajectory(i)``). Each set is
recorded ``--repeat`` times, alternating which recorder goes first; medians.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import recording_v3_baseline as v3  # noqa: E402

import arm26  # noqa: E402
from arm26 import recording as v4  # noqa: E402

#: Fields RunWriter sets itself (left out of the summaries handed to it).
_SET_BY_WRITER = ("index", "best_so_far", "best_index", "is_best", "t_start", "t_start_ns",
                  "duration", "n_samples")


def _record(module, path: Path, model, config, trajs, summaries) -> tuple[float, float, int]:
    """(write CPU s per episode, read CPU s, bytes) of one recorder."""
    cpu = 0.0
    with module.RunWriter(path, config, model, overwrite=True) as w:
        for k, (tr, s) in enumerate(zip(trajs, summaries, strict=True)):
            c0 = time.process_time()
            w.write_episode(k, tr, s)
            cpu += time.process_time() - c0
    c0 = time.process_time()
    run = module.read_run(path)
    for i in range(len(run)):
        run.trajectory(i)
    return cpu / len(trajs), time.process_time() - c0, path.stat().st_size


def _compare(name, model, config, trajs, summaries, n_run, repeat, tmp) -> dict:
    res: dict[str, list] = {"v3": [], "v4": []}
    empty = {}
    for key, mod in (("v3", v3), ("v4", v4)):
        with mod.RunWriter(tmp / f"empty-{key}.mcap", config, model, overwrite=True):
            pass
        empty[key] = (tmp / f"empty-{key}.mcap").stat().st_size
    for r in range(repeat):
        for key, mod in (("v3", v3), ("v4", v4))[::1 if r % 2 == 0 else -1]:
            res[key].append(_record(mod, tmp / f"{key}.mcap", model, config, trajs, summaries))
    out = {}
    for key, rows in res.items():
        size = rows[0][2]
        per_episode = (size - empty[key]) / len(trajs)
        out[key] = {"write_ms": 1e3 * statistics.median(r[0] for r in rows),
                    "read_ms": 1e3 * statistics.median(r[1] for r in rows) / len(trajs),
                    "kB": per_episode / 1e3, "MB": (empty[key] + per_episode * n_run) / 1e6}
    print(f"\n{name}: {len(trajs)} episodes, {np.mean([t.n for t in trajs]) * 0.002:.2f} s "
          f"on average; file projected to {n_run} episodes")
    print("| recorder | file [MB] | per episode [kB] | write [ms CPU / episode] | "
          "read [ms CPU / episode] |")
    print("|---|---|---|---|---|")
    for key, label in (("v3", "format 3 (baseline)"), ("v4", "format 4 (package)")):
        o = out[key]
        print(f"| {label} | {o['MB']:.1f} | {o['kB']:.1f} | {o['write_ms']:.2f} | "
              f"{o['read_ms']:.2f} |")
    o3, o4 = out["v3"], out["v4"]
    print(f"| ratio 4 / 3 | {o4['MB'] / o3['MB']:.2f} | {o4['kB'] / o3['kB']:.2f} | "
          f"{o4['write_ms'] / o3['write_ms']:.2f} | {o4['read_ms'] / o3['read_ms']:.2f} |")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="a run file of python -m arm26.run --cost je (format 4)")
    p.add_argument("--episodes", type=int, default=None, help="first N episodes (default all)")
    p.add_argument("--fixed-episodes", type=int, default=60,
                   help="episodes of the fixed 1 s set (default 60)")
    p.add_argument("--repeat", type=int, default=2, help="recordings per set (default 2)")
    args = p.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = v4.read_run(args.run)
    model = run.model()
    n = len(run) if args.episodes is None else min(args.episodes, len(run))
    trajs = [run.trajectory(i, full=True) for i in range(n)]
    summaries = [{k: v for k, v in e.items() if k not in _SET_BY_WRITER}
                 for e in run.episodes[:n]]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        # warm-up: compile both recorders' kernels
        for mod in (v3, v4):
            with mod.RunWriter(tmp / "warm.mcap", run.config, model, overwrite=True) as w:
                w.write_episode(0, trajs[0], summaries[0])
            mod.read_run(tmp / "warm.mcap").trajectory(0)
        _compare("default run (python -m arm26.run --cost je)", model, run.config, trajs,
                 summaries, len(run), args.repeat, tmp)
        rng = np.random.default_rng(0)
        fixed = [arm26.simulate(model, u, duration=1.0)
                 for u in rng.uniform(0.0, 1.0, size=(args.fixed_episodes, model.n_muscles))]
        _compare("fixed 1 s, random stimulations", model, {"bench": "fixed 1 s"}, fixed,
                 [{"J_total": float(k)} for k in range(len(fixed))], args.fixed_episodes,
                 args.repeat, tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
