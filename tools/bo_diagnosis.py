"""Why does a BO run stop improving? Repeats, best-so-far and the reference, per run file.

    python tools/bo_diagnosis.py RUN.mcap [RUN.mcap ...] [--reference ref.json] [--markdown]

For each run file (``python -m arm26.run`` output): its optimiser settings, the best J_opt and
the episode that found it, how many episodes re-ran a stimulation already run (closest earlier
u within 1e-9, and within 1e-3, Euclidean), how many were missed or infeasible, and where the
best-so-far curve last improved. With ``--reference`` (tools/reference_optimum.py's JSON) the
best is compared with the reference optimum of its cost. docs/optim.md ("Is the optimum
found?") has the table this printed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from arm26.recording import read_run


def closest_earlier(U: np.ndarray) -> np.ndarray:
    """Distance of every row after the first from the nearest earlier row."""
    return np.array([np.linalg.norm(U[:i] - U[i], axis=1).min() for i in range(1, len(U))])


def diagnose(path: str | Path) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        run = read_run(path)
    cfg = run.config
    eps = run.episodes
    U = np.array([e["u"] for e in eps], dtype=float)
    J = np.array([e.get("J_opt", e["J_total"]) for e in eps], dtype=float)
    usable = np.array([not e.get("missed", False) and e.get("feasible", True)
                       and math.isfinite(e.get("J_total", math.nan)) for e in eps])
    Jb = np.where(usable, J, np.inf)
    best = int(np.argmin(Jb))
    so_far = np.minimum.accumulate(Jb)
    improved = np.flatnonzero(np.diff(so_far) < 0) + 1
    d = closest_earlier(U)
    s = cfg["optimizer_settings"]
    return {
        "file": str(path), "cost": cfg["cost"], "optimizer": cfg["optimizer"],
        "mode": (cfg.get("constraint") or {}).get("mode", "penalty"),
        "seed": cfg["seed"], "beta": s.get("beta"), "ard": bool(s.get("ard", False)),
        "min_distance": s.get("min_distance", 0.0), "episodes": len(eps),
        "best_J_opt": float(J[best]), "best_index": best,
        "last_improvement": int(improved[-1]) if improved.size else 0,
        "repeats_1e-9": int((d < 1e-9).sum()), "repeats_1e-3": int((d < 1e-3).sum()),
        "missed": int(sum(bool(e.get("missed", False)) for e in eps)),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run files (.mcap)")
    p.add_argument("--reference", help="tools/reference_optimum.py JSON output")
    p.add_argument("--markdown", action="store_true", help="a markdown table")
    args = p.parse_args(argv)
    ref = {}
    if args.reference:
        ref = {r["cost"]: r["best_J_opt"] for r in json.loads(Path(args.reference).read_text())}
    rows = [diagnose(f) for f in args.runs]
    cols = ["cost", "optimizer", "seed", "beta", "ard", "min_distance", "episodes",
            "best_J_opt", "best_index", "last_improvement", "repeats_1e-9", "repeats_1e-3",
            "missed"]
    if ref:
        cols.append("vs_reference")
        for r in rows:
            j = ref.get(r["cost"])
            r["vs_reference"] = (f"{100 * (r['best_J_opt'] / j - 1):+.1f} %" if j else "-")
    if args.markdown:
        print("| " + " | ".join(cols) + " |")
        print("|" + "---|" * len(cols))
        for r in rows:
            print("| " + " | ".join(_fmt(r[c]) for c in cols) + " |")
    else:
        for r in rows:
            print("  ".join(f"{c}={_fmt(r[c])}" for c in cols))
    return 0


def _fmt(v) -> str:
    return f"{v:.5g}" if isinstance(v, float) else str(v)


if __name__ == "__main__":
    sys.exit(main())
