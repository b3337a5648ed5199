"""``python -m arm26.replay FILE``: look into a recorded run (docs/recording.md).

Without options, lists the episodes: index, J_total, status, settle time, endpoint and a mark
on every new best. With ``--episode best|N``:

* ``--plot OUT.png``: hand path in the x-z plane (with the bar of the point-to-manifold task and
  the start posture), tangential hand speed, muscle stimulations and forces over time;
* ``--video OUT.mp4``: the movement rendered headless by MuJoCo (EGL, else OSMesa) with
  imageio/ffmpeg (the optional extra ``arm26[video]``);
* ``--verify`` (also without ``--episode``: all episodes): re-simulates each chosen episode
  from the embedded MJCF and the logged u with the recorded settings and fails if any stored
  array differs by more than ``--tolerance`` (1e-9): the full-rate arrays at every sample, the
  muscle arrays at the stored 100 Hz rows, u, the number of samples and the status. The
  muscle arrays of a file written with ``muscle_series="viewing"`` (the default) are the
  viewing channel's rounded values: they must agree to that precision (half a unit of their
  last decimal, e.g. 5e-6 for the activities, 0.05 N for F_MTU) instead; the output says so.
  The output reports the differences, not only pass/fail: per episode the largest one (and
  on a mismatch every array over the tolerance with its difference), and at the end the
  largest absolute difference of each array over all checked episodes (0 on the machine and
  library versions that made the file; docs/recording.md, "Determinism").

Exit codes: 0 ok; 1 a verification failed; 2 bad arguments or an unreadable file; 3 video
not possible here (missing renderer or imageio/ffmpeg; the message says which).
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np

EXIT_OK, EXIT_MISMATCH, EXIT_USAGE, EXIT_UNAVAILABLE = 0, 1, 2, 3


class _Usage(Exception):
    """A bad argument (exit code 2)."""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m arm26.replay",
                                description="List, plot, render or verify the episodes of an "
                                            "arm26 run file.")
    p.add_argument("file", help="run file (.mcap) written by arm26.recording.RunWriter")
    p.add_argument("--episode", metavar="best|N", help="episode to show: its index or 'best' "
                   "(lowest J_total)")
    p.add_argument("--plot", metavar="OUT.png", help="write a figure of the episode")
    p.add_argument("--video", metavar="OUT.mp4", help="render the episode to a video")
    p.add_argument("--fps", type=float, default=50.0, help="video frame rate (default 50)")
    p.add_argument("--size", default="640x480", help="video size WxH (default 640x480)")
    p.add_argument("--verify", action="store_true",
                   help="re-simulate the chosen episodes (default: all) and compare")
    p.add_argument("--tolerance", type=float, default=1e-9,
                   help="largest allowed difference for --verify (default 1e-9)")
    p.add_argument("--render-child", default=None, help=argparse.SUPPRESS)
    return p


def _select(run, spec: str | None) -> list[int]:
    if spec is None:
        return list(range(len(run)))
    if not len(run):
        raise _Usage(f"{run.path}: no complete episode to choose from")
    if spec == "best":
        best = _best_index(run)
        if best < 0:
            raise _Usage(f"{run.path}: no episode with a J_total")
        return [best]
    try:
        i = int(spec)
    except ValueError:
        raise _Usage(f"--episode must be 'best' or an episode index, got {spec!r}") from None
    if not 0 <= i < len(run):
        raise _Usage(f"--episode {i} out of range: the file holds episodes 0..{len(run) - 1}")
    return [i]


def _fmt(x, spec: str = ".6g", width: int = 10) -> str:
    if x is None:
        return f"{'-':>{width}}"
    if isinstance(x, float) and not math.isfinite(x):
        return f"{str(x):>{width}}"
    return f"{x:>{width}{spec}}"


def list_episodes(run, out=None) -> None:
    """Print the run's configuration line and one row per episode."""
    out = out or sys.stdout
    cfg = run.config
    keys = [k for k in ("cost", "task", "optimizer", "optimiser", "seed", "budget") if k in cfg]
    desc = ", ".join(f"{k}={cfg[k]}" for k in keys)
    mode = (cfg.get("constraint") or {}).get("mode")
    if mode:
        desc += f", constraint={mode}" + (f" (tol {cfg['constraint']['tol']:g} m)"
                                           if mode == "task" else "")
    state = "complete" if run.complete else "INCOMPLETE (interrupted run)"
    print(f"{run.path}: {len(run)} episode(s), {state}" + (f"; {desc}" if desc else ""),
          file=out)
    if not len(run):
        return
    best = _best_index(run)
    print(f"{'index':>6} {'J_total':>12} {'status':<20} {'settle [s]':>10} "
          f"{'x_end [m]':>10} {'z_end [m]':>10} {'rest gap [mm]':>13}  best", file=out)
    for e in run.episodes:
        i = int(e["index"])
        end = e.get("endpoint") or [None, None]
        mark = "<== best" if i == best else ("*" if e.get("is_best") else "")
        if e.get("missed"):
            mark = (mark + " missed").strip()
        gap = e.get("rest_gap")
        print(f"{i:>6} {_fmt(float(e['J_total']), '.6g', 12)} {str(e.get('status')):<20} "
              f"{_fmt(e.get('settle_time'), '.3f')} {_fmt(end[0], '.4f')} "
              f"{_fmt(end[1], '.4f')} {_fmt(None if gap is None else 1e3 * gap, '.2f', 13)}"
              f"  {mark}", file=out)
    print("(* = new best so far; rest gap: distance of the last sample's hand from the posture "
          "the stimulation comes to rest in; missed: the task mode's episode did not arrive "
          "there, penalised)", file=out)


def _best_index(run) -> int:
    """The lowest J_total; in a task-mode run among the episodes that were not penalised."""
    eps = run.episodes
    J = [float(e["J_total"]) for e in eps]
    valid = [i for i, e in enumerate(eps) if not math.isnan(J[i])
             and not ((run.config.get("constraint") or {}).get("mode") == "task"
                      and e.get("penalised", False))]
    if not valid:
        valid = [i for i in range(len(eps)) if not math.isnan(J[i])]
    return int(min(valid, key=lambda i: J[i])) if valid else -1


# ----------------------------------------------------------------------------- plot
def _bar_x(run, model) -> float | None:
    """x of the bar when the run's task is the point-to-manifold one (else None)."""
    task = run.config.get("task", "manifold")
    name = task.get("name", task.get("kind", "")) if isinstance(task, dict) else str(task)
    if isinstance(task, dict):
        for k in ("bar_x", "x_target", "x_star", "target_x"):
            if isinstance(task.get(k), int | float):
                return float(task[k])
    if not any(w in name.lower() for w in ("manifold", "bar", "p2m")):
        return None
    for k in ("bar_x", "x_target", "x_star"):
        if isinstance(run.config.get(k), int | float):
            return float(run.config[k])
    import mujoco

    m = model.mj_model
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "bar")
    if g >= 0:
        return float(m.geom_pos[g, 0])
    return float(model.shoulder_xz[0] + 0.85 * model.arm_length)   # PAPER.md: 0.85 L


def _posture(model, q) -> np.ndarray:
    """(x, z) of shoulder, elbow and hand at joint angles q (MuJoCo kinematics)."""
    import mujoco

    m = model.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    pts = [d.xanchor[0], d.xanchor[1], d.site_xpos[model.hand_site_id]]
    return np.array([[p[0], p[2]] for p in pts])


def plot_episode(run, i: int, out: str | Path) -> Path:
    """Hand path (x-z, bar, start posture), speed profile, stimulations and forces."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .recording import muscle_time

    traj = run.trajectory(i)
    model = run.model()
    e = run.episodes[i]
    tm = muscle_time(traj)              # the muscle arrays are stored at 100 Hz
    fig, axes = plt.subplots(2, 2, figsize=(11, 8), constrained_layout=True)
    ax = axes[0, 0]
    pts = _posture(model, traj.q[0])
    ax.plot(pts[:, 0], pts[:, 1], "o-", color="0.6", lw=3, label="start posture")
    ax.plot(traj.hand[:, 0], traj.hand[:, 1], color="C0", lw=2, label="hand path")
    ax.plot(*traj.hand[-1], "x", color="C3", ms=10, label="end")
    bar = _bar_x(run, model)
    if bar is not None:
        ax.axvline(bar, color="C2", lw=4, alpha=0.6, label=f"bar (x = {bar:.3f} m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_title(f"episode {i}: J_total = {float(e['J_total']):.6g} ({e.get('status')})")
    ax.legend(loc="best", fontsize=8)

    ax = axes[0, 1]
    ax.plot(traj.t, traj.hand_speed, color="C0")
    if traj.settle_time is not None:
        ax.axvline(traj.settle_time, color="0.5", ls="--", label="settled")
        ax.legend(fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("tangential hand speed [m/s]")
    ax.set_title("speed profile")

    ax = axes[1, 0]
    for j, name in enumerate(traj.muscle_names):
        line, = ax.plot(tm, traj.act[:, j], label=f"{name} a")
        ax.axhline(traj.u[j], color=line.get_color(), ls=":", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("stimulation u (dotted), activity a")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7, ncol=3)
    ax.set_title("muscle stimulations and activities")

    ax = axes[1, 1]
    for j, name in enumerate(traj.muscle_names):
        ax.plot(tm, traj.f_mtu[:, j], label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("F_MTU [N]")
    ax.legend(fontsize=7, ncol=3)
    ax.set_title("muscle-tendon forces")
    fig.suptitle(f"{Path(run.path).name}")
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


# ----------------------------------------------------------------------------- verify
def verify(run, episodes: list[int], tolerance: float, out=None) -> bool:
    """Re-simulate the episodes and compare with the recording; True if all match.

    Every stored array is compared (:func:`arm26.recording.compare_trajectories`): q, qd, qdd,
    hand, hand_vel, tau at every sample, the muscle arrays at their stored rows (exactly, or
    to their stored precision in a "viewing" file), u; the number of samples and the status
    must be equal. An episode whose stored bytes are damaged (its chunk fails its checksum) is
    reported as such and the others are still checked.
    """
    out = out or sys.stdout
    from .recording import RecordingError, array_differences, compare_trajectories, resimulate

    model = run.model()
    ok = True
    precision: dict[str, float | None] = {}
    per_array: dict[str, float] = {}     # largest |difference| of each array over the episodes
    damaged: list[int] = []
    for i in episodes:
        try:
            traj = run.trajectory(i)
        except RecordingError as exc:    # one damaged chunk: say so, check the rest
            damaged.append(i)
            ok = False
            print(f"episode {i:>5}: DAMAGED, not verified", file=out)
            print(f"replay: {exc}", file=sys.stderr)
            continue
        fresh = resimulate(model, traj)
        diff, where = compare_trajectories(traj, fresh)
        diffs = array_differences(traj, fresh)
        good = diff <= tolerance
        ok &= good
        extra = f" (in {where})" if not good else ""
        if isinstance(diffs, dict):
            exact = max((d for d, p in diffs.values() if not p), default=0.0)
            rounded = {k: (d, p) for k, (d, p) in diffs.items() if p}
            for k, p in (traj.meta or {}).get("muscle_precision", {}).items():
                if p is None or p > 0:
                    precision[k] = p
            for k, (d, _) in diffs.items():
                per_array[k] = max(per_array.get(k, 0.0), d)
            if not good:     # every array over the tolerance, with its difference
                over = [f"{k} {d:.3g}" for k, (d, p) in diffs.items() if not p and d > tolerance]
                extra = f" (in {where}); over the tolerance: {', '.join(over) or where}"
        else:
            exact, rounded = diff, {}
        line = f"episode {i:>5}: max |difference| = {exact:.3g}"
        if rounded:
            k, (d, p) = max(rounded.items(), key=lambda kv: kv[1][0] / kv[1][1])
            line += f", muscle arrays {d:.2g} in {k} (viewing precision {p:g})"
        print(f"{line}  {'ok' if good else 'MISMATCH'}{extra}", file=out)
    if per_array:
        shown = ", ".join(f"{k} {d:.3g}" + ("*" if precision.get(k) else "")
                          for k, d in per_array.items())
        print(f"largest |difference| per array over {len(episodes)} episode(s): {shown}"
              + (" (* stored to the viewing precision)" if precision else ""), file=out)
    note = ""
    if precision:
        shown = ", ".join(f"{k} {p:g}" for k, p in precision.items() if p)
        missing = [k for k, p in precision.items() if p is None]
        note = (f"; muscle arrays of this muscle_series='viewing' file compared at the viewing "
                f"precision, half a unit of the last decimal shown: {shown}"
                + (f"; {', '.join(missing)} not recorded" if missing else ""))
    if damaged:
        note += f"; damaged, not verified: episode(s) {', '.join(map(str, damaged))}"
    print(f"verify: {'all ' + str(len(episodes)) + ' episode(s) match' if ok else 'FAILED'} "
          f"(tolerance {tolerance:g}{note})", file=out)
    return ok


# ----------------------------------------------------------------------------- video
def _render_video(run, i: int, out: Path, fps: float, size: tuple[int, int]) -> None:
    """Render in this process (MUJOCO_GL already set by the parent)."""
    import imageio.v2 as imageio
    import mujoco

    traj = run.trajectory(i)
    model = run.model()
    m = model.mj_model
    d = mujoco.MjData(m)
    width, height = size
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    renderer = mujoco.Renderer(m, height, width)
    cam = "side" if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "side") >= 0 else -1
    times = np.arange(0.0, float(traj.t[-1]) + 1e-12, 1.0 / fps)
    with imageio.get_writer(str(out), fps=fps, codec="libx264", quality=7,
                            macro_block_size=1) as writer:
        for t in times:
            k = min(int(round(t / traj.sample_dt)), traj.n - 1)
            d.qpos[:] = traj.q[k]
            d.qvel[:] = traj.qd[k]
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, camera=cam)
            writer.append_data(renderer.render())
    renderer.close()


def _video(args, i: int) -> int:
    try:
        import imageio  # noqa: F401
        import imageio_ffmpeg  # noqa: F401
    except ImportError as exc:
        print(f"error: --video needs imageio and imageio-ffmpeg ({exc.name} is not installed); "
              "install them with: pip install 'arm26[video]'", file=sys.stderr)
        return EXIT_UNAVAILABLE
    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        print(f"error: --size must be WxH, got {args.size!r}", file=sys.stderr)
        return EXIT_USAGE
    errors = []
    for backend in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
        cmd = [sys.executable, "-m", "arm26.replay", str(args.file), "--episode", str(i),
               "--video", str(args.video), "--fps", str(args.fps), "--size", f"{w}x{h}",
               "--render-child", backend]
        r = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if r.returncode == 0:
            print(f"wrote {args.video} (episode {i}, MuJoCo {backend} rendering)")
            return EXIT_OK
        tail = (r.stderr.strip().splitlines() or ["(no message)"])[-1]
        errors.append(f"{backend}: {tail}")
    print("error: no headless OpenGL renderer for MuJoCo (tried MUJOCO_GL=egl, then osmesa): "
          + "; ".join(errors), file=sys.stderr)
    return EXIT_UNAVAILABLE


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring); returns the exit code."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:          # argparse: exit 2 on bad usage, 0 for --help
        return int(exc.code or 0)
    from .recording import RecordingError, read_run

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            run = read_run(args.file)
        for c in caught:
            print(f"warning: {c.message}", file=sys.stderr)
    except (FileNotFoundError, RecordingError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE

    try:
        if args.render_child:
            _render_video(run, _select(run, args.episode)[0], Path(args.video), args.fps,
                          tuple(int(x) for x in args.size.split("x")))
            return EXIT_OK
        wants = args.plot or args.video
        if wants and args.episode is None:
            args.episode = "best"
        chosen = _select(run, args.episode)
        if not (wants or args.verify):
            if args.episode is None:
                list_episodes(run)
            else:
                from .recording.common import _dumps
                for i in chosen:
                    print(_dumps(run.episodes[i]))
            return EXIT_OK
        code = EXIT_OK
        if args.plot:
            print(f"wrote {plot_episode(run, chosen[0], args.plot)} (episode {chosen[0]})")
        if args.video:
            code = max(code, _video(args, chosen[0]))
        if args.verify and not verify(run, chosen, args.tolerance) and code == EXIT_OK:
            code = EXIT_MISMATCH
        return code
    except _Usage as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RecordingError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":  # pragma: no cover
    from ._cli import run as _run_cli

    _run_cli(main)
