"""Validate the rest-posture map against the simulator (docs/model.md, "Rest posture").

    python tools/validate_rest.py [--n 1000] [--seed 0] [--model PATH] [--run FILE.mcap ...]
                                  [--json OUT.json] [--markdown OUT.md]

For every stimulation (n uniform random ones, plus the episodes' u of the given run files) the
rest hand of :func:`arm26.rest.rest_postures` is compared with the last sample of the episode
simulated with the default settings. Episodes that hit the time cap unsettled are simulated
again with a 60 s cap and compared with that end. Every miss above 1 mm is classified:

* multistable: :func:`arm26.rest.rest_alternatives` lists another stable rest posture, and the
  simulated movement ends there (within 1 mm);
* still moving: even the 60 s episode did not settle;
* failed: the episode ended non-finite / non-physical;
* other: none of the above (these would be errors of the map).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import arm26
from arm26.rest import rest_alternatives, rest_postures

TOL = 1e-3


def validate(model, U: np.ndarray, label: str) -> dict:
    t0 = time.perf_counter()
    R = rest_postures(model, U)
    t_map = time.perf_counter() - t0
    t0 = time.perf_counter()
    trajs = arm26.simulate_batch(model, U, nthread=1)
    t_sim = time.perf_counter() - t0
    status = np.array([t.status for t in trajs])
    end = np.array([t.hand[-1] for t in trajs])
    gap5 = np.linalg.norm(end - R.hand, axis=1)
    capped = np.flatnonzero(status == "not_settled")
    final = end.copy()
    final_status = status.copy()
    if capped.size:
        long = arm26.simulate_batch(model, U[capped], time_cap=60.0, nthread=1)
        for k, i in enumerate(capped):
            final[i] = long[k].hand[-1]
            final_status[i] = long[k].status
    dist = np.linalg.norm(final - R.hand, axis=1)
    exceptions = []
    for i in np.flatnonzero(dist > TOL):
        kind = "other"
        if final_status[i] == "not_settled":
            kind = "still moving at 60 s"
        elif final_status[i] != "ok":
            kind = f"episode {final_status[i]}"
        else:
            alts = rest_alternatives(model, U[i])
            if len(alts) > 1 and np.min(np.linalg.norm(alts.hand[1:] - final[i], axis=1)) <= TOL:
                kind = "multistable"
        exceptions.append({
            "index": int(i), "u": U[i].round(6).tolist(), "kind": kind,
            "distance_m": float(dist[i]), "map_hand": R.hand[i].round(5).tolist(),
            "sim_hand": final[i].round(5).tolist(), "map_limit": R.limit[i].tolist(),
            "map_fold": bool(R.fold[i])})
    settled = status == "ok"
    out = {
        "label": label, "n": int(len(U)),
        "settled": int(settled.sum()), "capped": int(capped.size),
        "settled_within_1mm": int((dist[settled] <= TOL).sum()),
        "capped_within_1mm_at_60s": int((dist[capped] <= TOL).sum()),
        "within_1mm": int((dist <= TOL).sum()),
        "fraction_within_1mm": float((dist <= TOL).mean()),
        "median_distance_m": float(np.median(dist)),
        "map_at_limit": int(R.at_limit.sum()), "map_not_ok": int((~R.ok).sum()),
        "capped_gap_at_5s_m": {
            "median": float(np.median(gap5[capped])) if capped.size else None,
            "p90": float(np.quantile(gap5[capped], 0.9)) if capped.size else None,
            "max": float(gap5[capped].max()) if capped.size else None,
            "over_2mm": int((gap5[capped] > 2e-3).sum())},
        "exceptions": exceptions,
        "map_seconds_per_u": t_map / len(U), "sim_seconds_per_episode": t_sim / len(U),
    }
    return out


def markdown(results: list[dict]) -> str:
    lines = ["| set | n | settled (<= 5 s) | within 1 mm | capped | within 1 mm at 60 s | "
             "all within 1 mm | exceptions |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        kinds: dict[str, int] = {}
        for e in r["exceptions"]:
            kinds[e["kind"]] = kinds.get(e["kind"], 0) + 1
        exc = ", ".join(f"{v} {k}" for k, v in kinds.items()) or "none"
        lines.append(
            f"| {r['label']} | {r['n']} | {r['settled']} | {r['settled_within_1mm']} | "
            f"{r['capped']} | {r['capped_within_1mm_at_60s']} | {r['within_1mm']} "
            f"({100 * r['fraction_within_1mm']:.1f} %) | {exc} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--model", default=None)
    ap.add_argument("--run", nargs="*", default=[])
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None)
    a = ap.parse_args(argv)
    model = arm26.load_model(a.model)
    results = []
    if a.n > 0:
        U = np.random.default_rng(a.seed).uniform(size=(a.n, model.n_muscles))
        results.append(validate(model, U, f"uniform random (seed {a.seed})"))
    for path in a.run:
        from arm26.recording import read_run

        run = read_run(path)
        U = np.array([e["u"] for e in run.episodes], dtype=float)
        results.append(validate(model, U, f"episodes of {Path(path).name}"))
    md = markdown(results)
    print(md)
    for r in results:
        for e in r["exceptions"]:
            print(f"  {r['label']}: #{e['index']} {e['kind']}: {1e3 * e['distance_m']:.1f} mm "
                  f"(map {e['map_hand']}, simulated {e['sim_hand']}, limit {e['map_limit']})")
        print(f"  {r['label']}: capped episodes' last sample to rest: {r['capped_gap_at_5s_m']}; "
              f"map {1e3 * r['map_seconds_per_u']:.2f} ms/u, "
              f"simulation {1e3 * r['sim_seconds_per_episode']:.1f} ms/episode")
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    if a.markdown:
        Path(a.markdown).write_text(md + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
