"""python -m arm26.inspect [MODEL] [--plot OUT.png] [--strict]: check an arm's muscle geometry.

Prints, per muscle, at the start posture: moment arms (r = -dl/dq, positive when the muscle
turns the joint in its positive direction), l_MTU, the relative CE length of the relaxed start
and its passive (PEE) force; and over the workspace grid their ranges. Anything outside the
physiological ranges below is flagged; ``--strict`` makes flags an exit code 1.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

import numpy as np

from .equilibrium import posture_geometry, relaxed_start
from .model import ArmModel, load_model
from .muscle import pee_force, static_ce_length

#: Physiological ranges used for flags (docs/model.md).
MOMENT_ARM_RANGE = (0.005, 0.08)  # |r| of a muscle on a joint it crosses [m]
START_LAMBDA_RANGE = (0.85, 1.05)  # relative CE length at the relaxed start
WORKSPACE_LAMBDA_RANGE = (0.5, 1.6)  # passive relative CE length anywhere in the workspace
START_PASSIVE_MAX = 0.05  # PEE force at the relaxed start, fraction of F_max
#: Workspace grid (degrees): shoulder and elbow, clipped to the joint ranges.
SHOULDER_DEG = np.arange(-30.0, 151.0, 10.0)
ELBOW_DEG = np.arange(0.0, 151.0, 10.0)


@dataclass
class Report:
    table: str
    flags: list[str]


def workspace(model: ArmModel, shoulder_deg=SHOULDER_DEG, elbow_deg=ELBOW_DEG):
    """Posture grid within the joint ranges -> (postures (N, 2), l_MTU (N, n), arms (N, n, 2))."""
    m = model.mj_model
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    qs = []
    for s in np.deg2rad(shoulder_deg):
        for e in np.deg2rad(elbow_deg):
            q = np.array([s, e])
            if np.all(~m.jnt_limited.astype(bool) | ((q >= lo) & (q <= hi))):
                qs.append(q)
    geo = [posture_geometry(model, q) for q in qs]
    return (np.array(qs), np.array([g[0] for g in geo]), np.array([g[1] for g in geo]))


def inspect_model(model: ArmModel) -> Report:
    """The per-muscle table and the list of flags."""
    rs = relaxed_start(model)
    st = rs.statics
    params = model.params
    f_max = params["F_max"]
    passive0 = pee_force(st.l_ce, params)
    qs, l_mtu, arms = workspace(model)
    lam_ws = static_ce_length(l_mtu, 0.0, params) / params["l_CEopt"]
    start_arm = st.moment_arms
    crosses = np.abs(arms).max(axis=0) > 1e-9  # (n, 2): which joints each muscle crosses
    joints = ("shoulder", "elbow")
    head = (f"{'muscle':7s} {'r_sh':>7s} {'r_el':>7s} {'l_MTU':>7s} {'lam0':>6s} {'F_PEE0':>7s}"
            f"  {'r_sh range':>15s} {'r_el range':>15s} {'l_MTU range':>15s} {'lam range':>12s}")
    rows = [f"start posture q = ({np.rad2deg(rs.q[0]):.1f}, {np.rad2deg(rs.q[1]):.1f}) deg; "
            f"relaxed-start u0 = {np.round(rs.u0, 4).tolist()}; workspace grid: {len(qs)} "
            "postures, shoulder -30..150 deg, elbow 0..150 deg (within the joint ranges)",
            "moment arms r [m], lengths [m], lam = l_CE / l_CEopt, F_PEE0 [N] at the start",
            head]
    flags: list[str] = []
    for j, name in enumerate(model.muscle_names):
        rng = []
        for k in range(2):
            if crosses[j, k]:
                r = arms[:, j, k]
                rng.append(f"{r.min():+.4f}..{r.max():+.4f}")
                sign = np.sign(start_arm[j, k])
                if np.any(np.sign(r) != sign):
                    bad = qs[np.sign(r) != sign][0]
                    flags.append(f"{name}: {joints[k]} moment arm changes sign, e.g. at "
                                 f"q = ({np.rad2deg(bad[0]):.0f}, {np.rad2deg(bad[1]):.0f}) deg")
                mag = np.abs(r)
                if mag.min() < MOMENT_ARM_RANGE[0] or mag.max() > MOMENT_ARM_RANGE[1]:
                    flags.append(f"{name}: |{joints[k]} moment arm| spans {mag.min():.4f}.."
                                 f"{mag.max():.4f} m, outside {MOMENT_ARM_RANGE} m")
            else:
                rng.append("-")
        lam0 = st.lam[j]
        if not START_LAMBDA_RANGE[0] <= lam0 <= START_LAMBDA_RANGE[1]:
            flags.append(f"{name}: relaxed-start CE length {lam0:.3f} l_CEopt outside "
                         f"{START_LAMBDA_RANGE}")
        if passive0[j] > START_PASSIVE_MAX * f_max[j]:
            flags.append(f"{name}: passive force {passive0[j]:.1f} N at the start exceeds "
                         f"{START_PASSIVE_MAX:.0%} of F_max")
        lw = lam_ws[:, j]
        if lw.min() < WORKSPACE_LAMBDA_RANGE[0] or lw.max() > WORKSPACE_LAMBDA_RANGE[1]:
            flags.append(f"{name}: passive CE length spans {lw.min():.2f}..{lw.max():.2f} "
                         f"l_CEopt over the workspace, outside {WORKSPACE_LAMBDA_RANGE}")
        rows.append(
            f"{name:7s} {start_arm[j, 0]:+7.4f} {start_arm[j, 1]:+7.4f} {st.l_mtu[j]:7.4f} "
            f"{lam0:6.3f} {passive0[j]:7.2f}  {rng[0]:>15s} {rng[1]:>15s} "
            f"{l_mtu[:, j].min():.4f}..{l_mtu[:, j].max():.4f} {lw.min():5.2f}..{lw.max():5.2f}")
    return Report("\n".join(rows), flags)


def plot_moment_arms(model: ArmModel, path: str) -> None:
    """Moment arms over each joint angle (the other joint at its start angle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = model.start_qpos
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for k, (ax, label, sweep) in enumerate(zip(
            axes, ("shoulder", "elbow"), (np.linspace(-40, 170, 211), np.linspace(0, 150, 151)),
            strict=True)):
        lo, hi = np.rad2deg(model.mj_model.jnt_range[k])
        sweep = sweep[(sweep >= lo) & (sweep <= hi)]
        r = []
        for a in np.deg2rad(sweep):
            q = start.copy()
            q[k] = a
            r.append(posture_geometry(model, q)[1][:, k])
        r = np.array(r) * 100.0
        for j, name in enumerate(model.muscle_names):
            if np.abs(r[:, j]).max() > 1e-7:
                ax.plot(sweep, r[:, j], label=name)
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.axvline(np.rad2deg(start[k]), color="0.6", ls=":", lw=0.8)
        other = ("elbow", "shoulder")[k]
        ax.set(xlabel=f"{label} angle [deg]", ylabel=f"{label} moment arm [cm]",
               title=f"{label} ({other} at {np.rad2deg(start[1 - k]):.0f} deg)")
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def reach_on_bar(model: ArmModel, bar_distance: float | None = None, tol: float = 0.005,
                 samples: int = 24, seed: int = 0) -> dict:
    """Where the arm can come to rest on the bar (the feasible set of the point-to-manifold
    task, arm26.feasible): the lowest and highest rest heights z, their stimulations and
    postures, and ``samples`` projected feasible rest hands."""
    from .feasible import feasible_set
    from .rest import rest_postures
    from .tasks import PointToManifold

    task = PointToManifold.for_model(model, bar_distance=bar_distance)
    fs = feasible_set(model, task, tol)
    rng = np.random.default_rng(seed)
    z_min, z_max, u_min, u_max = fs.heights(rng)
    S = fs.sample(rng, samples)
    R = rest_postures(model, np.vstack([u_min, u_max, S]))
    z0 = float(model.shoulder_xz[1])
    return {"task": task, "bar_x": task.bar_x, "z_min": z_min, "z_max": z_max,
            "z_min_pct_L": (z_min - z0) / model.arm_length * 100.0,
            "z_max_pct_L": (z_max - z0) / model.arm_length * 100.0,
            "u_min": u_min, "u_max": u_max, "q_min": R.q[0], "q_max": R.q[1],
            "hands": R.hand[2:]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m arm26.inspect", description=__doc__.split("\n")[0])
    ap.add_argument("model", nargs="?", help="arm MJCF (default: the packaged arm26.xml)")
    ap.add_argument("--plot", metavar="OUT.png", help="write a figure of the moment arms")
    ap.add_argument("--strict", action="store_true", help="exit with 1 if anything is flagged")
    ap.add_argument("--reach", metavar="OUT.png", help="write a figure of where the arm can "
                    "come to rest on the bar (bar, start posture, reachable rest segment)")
    ap.add_argument("--bar-distance", type=float, metavar="METRES",
                    help="bar distance from the shoulder [m] (default 0.85 L)")
    ap.add_argument("--no-reach", action="store_true",
                    help="skip the rest heights on the bar (a few seconds)")
    args = ap.parse_args(argv)
    try:
        model = load_model(args.model)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"model: {model.path}  ({model.n_muscles} muscles, l1 = {model.upper_arm_length:.3f} "
          f"m, l2 = {model.forearm_length:.3f} m)")
    print(model.parameter_table())
    print()
    report = inspect_model(model)
    print(report.table)
    print()
    if report.flags:
        print(f"{len(report.flags)} flag(s):")
        for f in report.flags:
            print(f"  ! {f}")
    else:
        print("no flags: every muscle within the physiological ranges")
    if args.plot:
        plot_moment_arms(model, args.plot)
        print(f"wrote {args.plot}")
    if not args.no_reach or args.reach:
        try:
            reach = reach_on_bar(model, args.bar_distance)
        except ValueError as exc:
            print(f"rest on the bar: {exc}")
            return 1 if args.strict else 0
        print(f"rest on the bar at x = {reach['bar_x']:.4f} m (within 5 mm): heights "
              f"z = {reach['z_min']:.4f} .. {reach['z_max']:.4f} m "
              f"({reach['z_min_pct_L']:.1f} .. {reach['z_max_pct_L']:.1f} % of L above the "
              "shoulder)")
        for key in ("u_min", "u_max"):
            which = "lowest" if key == "u_min" else "highest"
            print(f"  {which}: u = {np.round(reach[key], 4).tolist()}, q = "
                  f"{np.round(np.rad2deg(reach['q_' + key[2:]]), 1).tolist()} deg")
        if args.reach:
            from . import plots

            fig = plots.rest_on_bar(model, reach["task"], (reach["z_min"], reach["z_max"]),
                                    reach["hands"], [reach["q_min"], reach["q_max"]])
            plots.save(fig, args.reach)
            print(f"wrote {args.reach}")
    return 1 if (args.strict and report.flags) else 0


if __name__ == "__main__":  # pragma: no cover
    from ._cli import run as _run_cli

    _run_cli(main)
