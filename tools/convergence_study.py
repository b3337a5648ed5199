"""Convergence study of the coupled muscle-skeleton integration (docs/simulation.md).

python tools/convergence_study.py [--n 100] [--seed 7] [--settings 1e-6:0.005 1e-7:0.02 ...]

arm26 integrates (q, qd, gamma, l_CE) with the adaptive Dormand-Prince 5(4) pair, whose two
settings are the relative tolerance rtol and the largest step. Each candidate (rtol, largest
step) simulates the same stimulations as a tight reference (rtol 1e-8, steps of at most 0.5 ms;
checked against rtol 1e-9 / 0.25 ms to about 0.003 %) and the study reports, per candidate and
duration (free, and a fixed 1 s), the worst endpoint difference [mm], the worst relative
difference of the peak hand speed [%] and of every J_opt of arm26.costs [%] (they
differentiate the trajectory up to jerk), the 95th percentile of each stimulation's worst cost
difference, how many stimulations have a cost more than 1 % off, and the evaluations per
episode. Criterion: endpoint within 0.1 mm, peak speed within 0.1 %, every cost within 1 %
for every stimulation. Stimulations: each muscle alone at full stimulation (the stiffest
cases), n uniform draws and n draws of uniform^3 (weak stimulations, long creeps).
"""

from __future__ import annotations

import argparse

import numpy as np

import arm26
from arm26 import costs
from arm26.sim import REFERENCE_SETTINGS

REFERENCE = (REFERENCE_SETTINGS["rtol"], REFERENCE_SETTINGS["timestep"])
CANDIDATES = ((1e-6, 0.005), (1e-6, 0.02), (1e-7, 0.005), (1e-7, 0.01), (1e-7, 0.02),
              (1e-7, 0.04))


def measure(model, U, rtol: float, max_step: float, duration: float | None) -> dict:
    """Endpoints, peak speeds, every J_opt (n, 9) and the mean evaluations per episode."""
    end, peak, J, evals = [], [], [], 0
    for u in U:
        tr = arm26.simulate(model, u, duration=duration, rtol=rtol, timestep=max_step, threads=1)
        evals += tr.meta["evaluations"]
        end.append(tr.endpoint)
        peak.append(tr.hand_speed.max())
        J.append([costs.j_opt(k, tr) for k in costs.BUILTIN])
    return {"end": np.array(end), "peak": np.array(peak), "J": np.array(J),
            "evals": evals / len(U)}


def compare(run: dict, ref: dict) -> dict:
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = np.abs(run["J"] - ref["J"]) / np.abs(ref["J"])
    worst_per_row = np.nanmax(np.where(ref["J"] == 0, 0.0, rel), axis=1) * 100
    return {"endpoint_mm": float(np.linalg.norm(run["end"] - ref["end"], axis=1).max() * 1e3),
            "peak_pct": float((np.abs(run["peak"] - ref["peak"]) / ref["peak"]).max() * 100),
            "cost_pct": float(worst_per_row.max()),
            "cost_p95_pct": float(np.percentile(worst_per_row, 95)),
            "rows_over_1pct": int((worst_per_row > 1.0).sum()),
            "evals": run["evals"]}


def _setting(text: str) -> tuple[float, float]:
    rtol, step = text.split(":")
    return float(rtol), float(step)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="draws of each random kind")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--settings", nargs="+", type=_setting, default=CANDIDATES,
                    metavar="RTOL:MAX_STEP", help="candidates (default: the table's six)")
    args = ap.parse_args()
    model = arm26.load_model()
    rng = np.random.default_rng(args.seed)
    U = np.vstack([np.eye(6), rng.uniform(size=(args.n, 6)), rng.uniform(size=(args.n, 6)) ** 3])
    print(f"{len(U)} stimulations; reference rtol {REFERENCE[0]:g}, largest step "
          f"{REFERENCE[1] * 1e3:g} ms")
    print(f"{'rtol':>6s} {'step':>6s} {'duration':>8s} {'endpoint':>9s} {'peak':>7s} "
          f"{'cost':>7s} {'cost p95':>8s} {'>1 %':>5s} {'evals':>7s}  criterion")
    for duration in (None, 1.0):
        ref = measure(model, U, *REFERENCE, duration)
        for rtol, step in args.settings:
            c = compare(measure(model, U, rtol, step, duration), ref)
            ok = c["endpoint_mm"] < 0.1 and c["peak_pct"] < 0.1 and c["cost_pct"] < 1.0
            print(f"{rtol:6.0e} {step * 1e3:4.0f}ms {str(duration or 'free'):>8s} "
                  f"{c['endpoint_mm']:7.4f}mm {c['peak_pct']:6.3f}% {c['cost_pct']:6.2f}% "
                  f"{c['cost_p95_pct']:7.3f}% {c['rows_over_1pct']:5d} {c['evals']:7.0f}  "
                  f"{'yes' if ok else 'no'}", flush=True)


if __name__ == "__main__":
    main()
