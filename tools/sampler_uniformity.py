"""How uniform is the feasible-set sampler? (docs/model.md, "The feasible set of a task")

    python tools/sampler_uniformity.py [--n 400] [--draws 40000] [--tol 0.005] [--json OUT]

The bar task's feasible set F = {u in [0, 1]^6 : |x_rest(u) - x*| <= tol} is a thin band, so
exact uniform samples of it come from rejection: uniform u, kept when its rest hand is within tol
of the bar. ``FeasibleSet.sample`` instead projects uniform u onto the band's centre. This tool
draws both and compares, per muscle stimulation u_i and for the rest height z, the two
distributions (two-sample Kolmogorov-Smirnov statistic and p-value), and their mean
nearest-neighbour distances (coverage).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from scipy import stats
from scipy.spatial import cKDTree

import arm26
from arm26.feasible import feasible_set
from arm26.rest import rest_postures
from arm26.tasks import PointToManifold


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=400, help="projected samples")
    ap.add_argument("--draws", type=int, default=40000, help="uniform draws for rejection")
    ap.add_argument("--tol", type=float, default=0.005)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    model = arm26.load_model()
    task = PointToManifold.for_model(model)
    fs = feasible_set(model, task, a.tol)
    t0 = time.perf_counter()
    U = np.random.default_rng(1).uniform(size=(a.draws, model.n_muscles))
    R = rest_postures(model, U)
    keep = R.ok & (np.abs(R.hand[:, 0] - task.bar_x) <= a.tol)
    exact, z_exact = U[keep], R.hand[keep, 1]
    t_rej = time.perf_counter() - t0
    t0 = time.perf_counter()
    proj = fs.sample(np.random.default_rng(2), a.n)
    t_proj = time.perf_counter() - t0
    z_proj = rest_postures(model, proj).hand[:, 1]
    rows = {}
    for i, name in enumerate(model.muscle_names):
        ks = stats.ks_2samp(exact[:, i], proj[:, i])
        rows[f"u {name}"] = {"ks": float(ks.statistic), "p": float(ks.pvalue),
                             "mean_exact": float(exact[:, i].mean()),
                             "mean_projected": float(proj[:, i].mean())}
    ks = stats.ks_2samp(z_exact, z_proj)
    rows["rest height z"] = {"ks": float(ks.statistic), "p": float(ks.pvalue),
                             "mean_exact": float(z_exact.mean()),
                             "mean_projected": float(z_proj.mean())}
    m = min(len(exact), len(proj))
    nn_exact = cKDTree(exact[:m]).query(exact[:m], k=2)[0][:, 1].mean()
    nn_proj = cKDTree(proj[:m]).query(proj[:m], k=2)[0][:, 1].mean()
    out = {"tol": a.tol, "draws": a.draws, "accepted": int(keep.sum()),
           "acceptance": float(keep.mean()), "projected": int(len(proj)),
           "seconds_per_exact_sample": t_rej / max(1, keep.sum()),
           "seconds_per_projected_sample": t_proj / max(1, len(proj)),
           "nearest_neighbour_mean": {"exact": float(nn_exact), "projected": float(nn_proj),
                                      "n": int(m)},
           "marginals": rows}
    print(f"rejection: {keep.sum()} of {a.draws} uniform draws within {a.tol} m "
          f"({100 * keep.mean():.2f} %), {1e3 * out['seconds_per_exact_sample']:.1f} ms per "
          f"exact sample; projection: {len(proj)} samples, "
          f"{1e3 * out['seconds_per_projected_sample']:.1f} ms each")
    print("| marginal | KS statistic | p | mean (rejection) | mean (projection) |")
    print("|---|---|---|---|---|")
    for k, r in rows.items():
        print(f"| {k} | {r['ks']:.3f} | {r['p']:.2g} | {r['mean_exact']:.3f} | "
              f"{r['mean_projected']:.3f} |")
    print(f"mean nearest-neighbour distance in u ({m} points each): rejection {nn_exact:.3f}, "
          f"projection {nn_proj:.3f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
