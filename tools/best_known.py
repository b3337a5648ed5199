"""The best known J_opt of each cost, re-scored with today's simulator settings.

    python tools/best_known.py DIR [DIR ...] [--ref REF.json ...] [--top 3] [--json OUT.json]

Collects the best movement of every task-mode, free-duration, point-to-manifold run JSON found
under the folders (``python -m arm26.run`` and ``python -m arm26.paper`` write them) and the
best u of CMA-ES reference files (``tools/reference_optimum.py --json``), keeps per cost the
``--top`` lowest J_opt, and scores each u again as ``tools/reference_optimum.py`` does, at the
simulator's current defaults: its rest posture must meet the bar within the tolerance, the
movement must come to rest there (within the tolerance), then J_opt. A best known value made
at other integrator settings (before 2026-12-17 night: rtol 1e-6, 5 ms) is thus checked to
hold at today's. docs/optim.md ("Is the optimum found?") has the table.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from reference_optimum import score_movement

import arm26
from arm26.feasible import DEFAULT_TOL, feasible_set
from arm26.tasks import PointToManifold


def candidates(folders: list[str], refs: list[str]) -> dict[str, list[dict]]:
    """cost -> [{"J": recorded J_opt, "u": list, "sim": settings, "source": path}]."""
    found: dict[str, list[dict]] = defaultdict(list)
    for folder in folders:
        for dp, _, files in os.walk(folder):
            for f in files:
                if not f.endswith(".json"):
                    continue
                try:
                    d = json.loads(Path(dp, f).read_text())
                except (OSError, ValueError):
                    continue
                if not isinstance(d, dict) or "best" not in d or "config" not in d:
                    continue
                c, b = d["config"], d["best"]
                mode = (c.get("constraint") or {}).get("mode") if isinstance(
                    c.get("constraint"), dict) else c.get("constraint")
                if (mode != "task" or c.get("duration") is not None
                        or (c.get("task") or {}).get("type") != "point_to_manifold"
                        or b.get("J_opt") is None or not isinstance(b.get("u"), dict)):
                    continue
                found[c["cost"]].append({"J": float(b["J_opt"]), "u": list(b["u"].values()),
                                         "sim": c.get("sim") or "legacy",
                                         "source": str(Path(dp, f))})
    for ref in refs:
        for r in json.loads(Path(ref).read_text()):
            if r.get("best_u") is not None:
                found[r["cost"]].append({"J": float(r["best_J_opt"]), "u": r["best_u"],
                                         "sim": "legacy (CMA-ES)", "source": ref})
    return found


def rescore(model, cost: str, u: np.ndarray, tol: float = DEFAULT_TOL) -> tuple[float, str]:
    """(J_opt at today's defaults, "ok") or (nan, why the movement does not fulfil the task):
    as reference_optimum.py scores a point inside the band."""
    task = PointToManifold.for_model(model)
    if not feasible_set(model, task, tol).feasible(u[None])[0]:
        return math.nan, "rest posture off the band"
    return score_movement(model, cost, task, u, tol)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+")
    ap.add_argument("--ref", nargs="*", default=[], help="CMA-ES reference JSON files")
    ap.add_argument("--top", type=int, default=3)
    ap.add_argument("--json", help="write the rows here")
    a = ap.parse_args(argv)
    model = arm26.load_model()
    rows = []
    print("| cost | recorded J_opt | settings | source | J_opt today | change | verdict |")
    print("|---|---|---|---|---|---|---|")
    for cost, cands in sorted(candidates(a.folders, a.ref).items()):
        seen: list[np.ndarray] = []
        for c in sorted(cands, key=lambda c: c["J"]):
            u = np.asarray(c["u"], dtype=float)
            if any(np.array_equal(u, s) for s in seen):
                continue
            seen.append(u)
            J, why = rescore(model, cost, u)
            rows.append({**c, "cost": cost, "J_today": J, "verdict": why})
            change = f"{100 * (J / c['J'] - 1):+.3f} %" if math.isfinite(J) else "—"
            print(f"| {cost} | {c['J']:.6g} | {c['sim']} | {c['source']} | {J:.6g} | "
                  f"{change} | {why} |", flush=True)
            if len(seen) == a.top:
                break
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
