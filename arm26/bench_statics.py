"""python -m arm26.bench statics: the rest-posture map's speed, as ratios against a simulation.

Measured in one process (best of ``--repeat``), on ``--n`` uniform random stimulations:

* the baseline: one episode of :func:`arm26.simulate` (free duration, until rest or the 5 s cap);
* a rest posture with its derivatives, warm-started as the optimiser's constraint callbacks do
  (a local solve from the rest posture of a stimulation 0.01 away, moved along its implicit-
  function derivative), per stimulation when many are solved in one call, and for one
  stimulation per call (the Python call included);
* the same warm batch on MuJoCo's own position stages (mj_kinematics ... mj_jacSite through
  its C API) instead of the compiled statics of arm26/_geometry.py, for the ratio of the two;
* the optimiser's constraint callback (:class:`arm26.feasible.TaskConstraint`, bar task) for
  one u per call, as SLSQP calls it inside a constrained ask;
* a rest posture from scratch (the descent from the start posture, the map's default);
* the continuation alternative (``RestOptions(method="continuation")``).

Targets (issue 10): a warm-started rest posture with derivatives <= 20 us and <= 1/1000 of one
episode's simulation time. Absolute times depend on the machine and its load; the ratios
against the episode measured in the same process are the robust figures.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def _best(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv: list[str] | None = None) -> int:
    import mujoco

    import arm26
    from arm26.feasible import TaskConstraint, feasible_set
    from arm26.rest import RestOptions, _solver, rest_posture, rest_postures
    from arm26.tasks import PointToManifold

    ap = argparse.ArgumentParser(prog="python -m arm26.bench statics", description=__doc__)
    ap.add_argument("--model", help="arm MJCF (default: the packaged arm26.xml)")
    ap.add_argument("--n", type=int, default=200, help="stimulations (default 200)")
    ap.add_argument("--episodes", type=int, default=8, help="simulated episodes (default 8)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if min(a.n, a.episodes, a.repeat) < 1:
        ap.error("--n, --episodes and --repeat must be >= 1")
    model = arm26.load_model(a.model)
    rng = np.random.default_rng(a.seed)
    U = rng.uniform(size=(a.n, model.n_muscles))
    near = np.clip(U + rng.normal(scale=0.01, size=U.shape), 0.0, 1.0)
    # compile and warm everything once
    arm26.simulate(model, U[0], duration=0.05)
    R = rest_postures(model, U)
    # the warm start of the optimiser's callbacks: the neighbour's rest posture moved along
    # its implicit-function derivative
    q0 = R.q + np.einsum("mjn,mn->mj", R.dq_du, near - U)
    rest_postures(model, near[:2], q_init=q0[:2])
    cont = RestOptions(method="continuation")
    rest_postures(model, U[:2], options=cont)

    k = min(a.n, 50)
    # the optimiser's constraint callback: one u per call near the feasible set's pool
    solver = _solver(model)
    tc = TaskConstraint(feasible_set(model, PointToManifold.for_model(model)), seed=a.seed,
                        pool_size=16)
    pool = tc.pool
    X = np.clip(pool[rng.integers(len(pool), size=a.n)]
                + rng.normal(scale=0.01, size=(a.n, model.n_muscles)), 0.0, 1.0)

    def constraint_calls():
        tc.begin_ask()
        for x in X[:k]:
            tc.fun(x)

    constraint_calls()
    def warm_mujoco():
        with solver.mujoco_path():
            rest_postures(model, near, q_init=q0)

    warm_mujoco()
    t_sim = _best(lambda: [arm26.simulate(model, u) for u in U[:a.episodes]], a.repeat)
    t_sim /= a.episodes
    t_warm = _best(lambda: rest_postures(model, near, q_init=q0), a.repeat) / a.n
    t_warm_mj = (_best(warm_mujoco, a.repeat) / a.n) if solver.geometry.supported else None
    t_one = _best(lambda: [rest_posture(model, near[i], q_init=q0[i]) for i in range(k)],
                  a.repeat) / k
    t_tc = _best(constraint_calls, a.repeat) / k
    t_cold = _best(lambda: rest_postures(model, U), a.repeat) / a.n
    t_cont = _best(lambda: rest_postures(model, U[:k], options=cont), a.repeat) / k

    geometry = ("compiled statics (arm26/_geometry.py)" if solver.geometry.supported else
                f"MuJoCo's functions ({solver.geometry.reason})")
    print(f"arm26.bench statics  |  {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, "
          f"MuJoCo {mujoco.__version__}; best of {a.repeat}; load average "
          f"{os.getloadavg()[0]:.1f}")
    print(f"model {model.path}; {a.n} uniform random u (seed {a.seed}), warm starts from the "
          "first-order prediction from a u 0.01 away; geometry: " + geometry)
    print()
    print(f"  {'':58s} {'us':>10s} {'/ episode':>10s} {'target':>16s}")
    rows = [("simulate, one episode (baseline)", t_sim, ""),
            ("rest posture + derivatives, warm, per u in a batch call", t_warm,
             "<= 20 us, 1/1000"),
            ("  the same on MuJoCo's own position stages", t_warm_mj, ""),
            ("rest posture + derivatives, warm, one u per call", t_one, ""),
            ("constraint callback (TaskConstraint.fun), one u per call", t_tc, ""),
            ("rest posture from scratch (descent from the start)", t_cold, ""),
            ("rest posture by continuation (the alternative)", t_cont, "")]
    rows = [r for r in rows if r[1] is not None]
    for label, t, target in rows:
        print(f"  {label:58s} {t * 1e6:10.1f} {t / t_sim:10.2e} {target:>16s}")
    met_abs = t_warm * 1e6 <= 20.0
    met_rel = t_warm / t_sim <= 1e-3
    print()
    print(f"  warm rest posture: {t_warm * 1e6:.1f} us ({'met' if met_abs else 'MISSED'} "
          f"<= 20 us); 1/{t_sim / t_warm:.0f} of an episode ({'met' if met_rel else 'MISSED'} "
          "<= 1/1000)")
    return 0 if (met_abs and met_rel) else 1


if __name__ == "__main__":  # pragma: no cover
    import sys

    from ._cli import run as _run_cli

    _run_cli(lambda: main(sys.argv[1:]))
