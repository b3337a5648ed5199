"""Is the optimum found? A reference optimum of each cost on the task's feasible set by CMA-ES.

    python tools/reference_optimum.py [--costs je en ...] [--evals 3000] [--seed 0]
                                      [--study DIR] [--json OUT.json] [--markdown OUT.md]

For each cost, CMA-ES (the ``cma`` package, dev extra) with IPOP restarts searches
z in [0, 1]^6; a z whose rest hand is within the task's band is taken as it is, any other one
is mapped onto the band's centre (``FeasibleSet.project``: a nearby stimulation whose rest hand
is on the bar, checked by the rest-posture map); it is simulated with the run's settings, and
scored by J_opt if the movement came to rest where its rest posture was checked (within the
task tolerance), else by a penalty (worst J seen + 10 % of the range). At least ``--evals``
simulations per cost. The best J_opt is compared with the best J of the task-mode study's BO
run (``--study DIR``: its ``runs/manifold_<cost>_bo_seed0.mcap``). docs/optim.md has the
table.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

import arm26
from arm26 import costs as _costs
from arm26.feasible import DEFAULT_TOL, feasible_set
from arm26.rest import rest_postures
from arm26.tasks import PointToManifold


def score_movement(model, cost: str, task, u: np.ndarray, tol: float = DEFAULT_TOL
                   ) -> tuple[float, str]:
    """(J_opt, "ok") of the movement of ``u`` if it comes to rest where its rest posture was
    checked (within ``tol``), else (nan, why not)."""
    traj = arm26.simulate(model, u)
    gap = float(np.linalg.norm(traj.hand[-1] - rest_postures(model, u[None]).hand[0]))
    if traj.status.startswith("failed") or gap > tol:
        return math.nan, f"{traj.status}, {1e3 * gap:.1f} mm from its rest posture"
    return float(_costs.terms(cost, traj, task)["J_opt"]), "ok"


class Objective:
    """J_opt of the projected stimulation (penalised where the task is not fulfilled)."""

    def __init__(self, model, cost: str, tol: float = DEFAULT_TOL):
        self.model = model
        self.cost = cost
        self.task = PointToManifold.for_model(model)
        self.fs = feasible_set(model, self.task, tol)
        self.tol = tol
        self.n_sim = 0
        self.best = (math.inf, None)
        self.hi, self.lo = -math.inf, math.inf
        self.history: list[float] = []

    def penalty(self) -> float:
        if not math.isfinite(self.hi):
            return 1e6
        return self.hi + 0.1 * max(self.hi - self.lo, abs(self.hi), 1e-6)

    def __call__(self, z) -> float:
        z = np.clip(np.asarray(z, dtype=float), 0.0, 1.0)
        if self.fs.feasible(z[None])[0]:  # inside the band already: the point itself
            u = z
        else:  # else onto the band's centre (a point of the band, reachable from anywhere)
            p = self.fs.project(z)
            if not p.success:
                return self.penalty()
            u = p.u
        J, _ = score_movement(self.model, self.cost, self.task, u, self.tol)
        self.n_sim += 1
        if not math.isfinite(J):
            return self.penalty()
        self.hi, self.lo = max(self.hi, J), min(self.lo, J)
        self.history.append(J)
        if J < self.best[0]:
            self.best = (J, u.copy())
        return J


def reference(model, cost: str, evals: int, seed: int) -> dict:
    import cma

    f = Objective(model, cost)
    t0 = time.perf_counter()
    restarts = 0
    popsize = 8
    while f.n_sim < evals:
        x0 = np.random.default_rng([seed, restarts]).uniform(0.2, 0.8, model.n_muscles)
        es = cma.CMAEvolutionStrategy(
            x0, 0.25, {"bounds": [0.0, 1.0], "popsize": popsize, "seed": seed + restarts + 1,
                       "verbose": -9, "maxfevals": evals - f.n_sim + popsize})
        while not es.stop() and f.n_sim < evals:
            X = es.ask()
            es.tell(X, [f(x) for x in X])
        restarts += 1
        popsize *= 2  # IPOP
    return {"cost": cost, "best_J_opt": f.best[0], "best_u": f.best[1].tolist(),
            "simulations": f.n_sim, "restarts": restarts,
            "seconds": time.perf_counter() - t0}


def bo_best(study: Path, cost: str) -> float | None:
    from arm26.recording import read_run

    path = study / "runs" / f"manifold_{cost}_bo_seed0.mcap"
    if not path.exists():
        return None
    eps = read_run(path).episodes
    J = [e["J_total"] for e in eps if not e.get("penalised", False)]
    return float(min(J)) if J else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--costs", nargs="*", default=list(_costs.COSTS))
    ap.add_argument("--evals", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--study", default=None, help="the task-mode study folder (BO results)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None)
    a = ap.parse_args(argv)
    model = arm26.load_model()
    rows = []
    for cost in a.costs:
        r = reference(model, cost, a.evals, a.seed)
        if a.study:
            r["bo_best_J_opt"] = bo_best(Path(a.study), cost)
            if r["bo_best_J_opt"] is not None:
                r["bo_over_reference"] = r["bo_best_J_opt"] / r["best_J_opt"] - 1.0
        rows.append(r)
        print(json.dumps({k: v for k, v in r.items() if k != "best_u"}), flush=True)
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1))
    lines = ["| cost | reference J_opt (CMA-ES) | simulations | BO J_opt (610 episodes) | "
             "BO vs reference |", "|---|---|---|---|---|"]
    for r in rows:
        bo = r.get("bo_best_J_opt")
        rel = r.get("bo_over_reference")
        lines.append(f"| {r['cost']} | {r['best_J_opt']:.5g} | {r['simulations']} | "
                     f"{'-' if bo is None else f'{bo:.5g}'} | "
                     f"{'-' if rel is None else f'{100 * rel:+.1f} %'} |")
    print("\n".join(lines))
    if a.markdown:
        Path(a.markdown).write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
