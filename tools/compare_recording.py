"""Side by side, on the same episodes, in one process: the format-3 recorder
(tools/recording_v3_baseline.py, before issue 13), arm26.recording as of a git revision
(``--baseline``: the format-4 package of commit 7a82b64 by default, or e.g. 16f6213, format 5
before its simplification; extracted from git at run time) and the package as it is.

    python tools/compare_recording.py RUN.mcap [--episodes N] [--fixed-episodes M]
                                      [--baseline REV] [--repeat K]

RUN.mcap is a run file of ``python -m arm26.run --cost je`` (the default run, 610 episodes).
Its episodes are re-simulated at full resolution (``run.trajectory(i, full=True)``: bit for bit
what the run simulated) and recorded again by every recorder, with the run's own summaries;
``--episodes N`` takes the first N and projects the file to the run's length (per-episode
bytes times the episodes, plus the fixed part). The second set: M random stimulations (seed 0)
simulated for a fixed 1 s. Per recorder: file size, CPU time of ``write_episode`` per episode,
CPU time to read the file back (``read_run`` and every ``trajectory(i)``). Each set is
recorded ``--repeat`` times, the recorders' order rotating; medians.
"""

from __future__ import annotations

import argparse
import importlib
import re
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import recording_v3_baseline as v3  # noqa: E402

import arm26  # noqa: E402
from arm26 import recording as v5  # noqa: E402

#: Fields RunWriter sets itself (left out of the summaries handed to it).
_SET_BY_WRITER = ("index", "best_so_far", "best_index", "is_best", "t_start", "t_start_ns",
                  "duration", "n_samples")
#: The last commit of the format-4 package.
FORMAT_4 = "7a82b64"


def baseline(rev: str, where: Path):
    """arm26/recording of commit ``rev`` as the package ``recording_baseline`` in ``where``
    (its imports of the rest of arm26 made absolute)."""
    root = Path(__file__).resolve().parents[1]
    names = subprocess.run(["git", "-C", str(root), "ls-tree", "-r", "--name-only", rev,
                            "arm26/recording/"], capture_output=True, text=True, check=True)
    for name in names.stdout.split():
        data = subprocess.run(["git", "-C", str(root), "show", f"{rev}:{name}"],
                              capture_output=True, check=True).stdout
        out = where / "recording_baseline" / Path(name).relative_to("arm26/recording")
        out.parent.mkdir(parents=True, exist_ok=True)
        if name.endswith(".py"):
            data = re.sub(rb"from \.\.(\w*) import", lambda m: b"from arm26" + (
                b"." + m.group(1) if m.group(1) else b"") + b" import", data)
        out.write_bytes(data)
    sys.path.insert(0, str(where))
    return importlib.import_module("recording_baseline")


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


def _compare(name, recorders, model, config, trajs, summaries, n_run, repeat, tmp) -> dict:
    res: dict[str, list] = {key: [] for key in recorders}
    empty = {}
    for key, mod in recorders.items():
        with mod.RunWriter(tmp / f"empty-{key}.mcap", config, model, overwrite=True):
            pass
        empty[key] = (tmp / f"empty-{key}.mcap").stat().st_size
    keys = list(recorders)
    for r in range(repeat):
        for key in keys[r % len(keys):] + keys[:r % len(keys)]:
            res[key].append(_record(recorders[key], tmp / f"{key}.mcap", model, config, trajs,
                                    summaries))
    out = {}
    for key, rows in res.items():
        per_episode = (rows[0][2] - empty[key]) / len(trajs)
        out[key] = {"MB": (empty[key] + per_episode * n_run) / 1e6, "kB": per_episode / 1e3,
                    "write": 1e3 * statistics.median(r[0] for r in rows),
                    "read": 1e3 * statistics.median(r[1] for r in rows) / len(trajs)}
    print(f"\n{name}: {len(trajs)} episodes, {np.mean([t.n for t in trajs]) * 0.002:.2f} s "
          f"on average; file projected to {n_run} episodes")
    print("| recorder | file [MB] | per episode [kB] | write [ms CPU / episode] | "
          "read [ms CPU / episode] |")
    print("|---|---|---|---|---|")
    for key, o in out.items():
        print(f"| {key} | {o['MB']:.1f} | {o['kB']:.1f} | {o['write']:.2f} | "
              f"{o['read']:.2f} |")
    now, *before = reversed(list(out))
    for b in before:
        print(f"| ratio {now} / {b} | " + " | ".join(
            f"{out[now][k] / out[b][k]:.2f}" for k in ("MB", "kB", "write", "read")) + " |")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="a run file of python -m arm26.run --cost je")
    p.add_argument("--episodes", type=int, default=None, help="first N episodes (default all)")
    p.add_argument("--fixed-episodes", type=int, default=60,
                   help="episodes of the fixed 1 s set (default 60)")
    p.add_argument("--repeat", type=int, default=3, help="recordings per set (default 3)")
    p.add_argument("--baseline", default=FORMAT_4,
                   help=f"git revision of the package to compare with (default {FORMAT_4}, "
                        "format 4)")
    args = p.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = v5.read_run(args.run)
    model = run.model()
    n = len(run) if args.episodes is None else min(args.episodes, len(run))
    trajs = [run.trajectory(i, full=True) for i in range(n)]
    summaries = [{k: v for k, v in e.items() if k not in _SET_BY_WRITER}
                 for e in run.episodes[:n]]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        recorders = {"format 3": v3, f"at {args.baseline}": baseline(args.baseline, tmp),
                     "this package": v5}
        for mod in recorders.values():     # warm-up: compile the recorders' kernels
            with mod.RunWriter(tmp / "warm.mcap", run.config, model, overwrite=True) as w:
                w.write_episode(0, trajs[0], summaries[0])
            mod.read_run(tmp / "warm.mcap").trajectory(0)
        _compare("default run (python -m arm26.run --cost je)", recorders, model, run.config,
                 trajs, summaries, len(run), args.repeat, tmp)
        rng = np.random.default_rng(0)
        fixed = [arm26.simulate(model, u, duration=1.0)
                 for u in rng.uniform(0.0, 1.0, size=(args.fixed_episodes, model.n_muscles))]
        _compare("fixed 1 s, random stimulations", recorders, model, {"bench": "fixed 1 s"},
                 fixed, [{"J_total": float(k)} for k in range(len(fixed))],
                 args.fixed_episodes, args.repeat, tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
