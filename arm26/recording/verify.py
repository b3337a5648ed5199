"""Re-simulation checks of a stored trajectory (``run.trajectory(i, full=True)``,
``python -m arm26.replay --verify``)."""

from __future__ import annotations

import math

import numpy as np

from ..model import ArmModel
from ..trajectory import TIME_SERIES, Trajectory
from .common import MUSCLE_FIELDS

#: Largest absolute difference a re-simulation may show against a stored array.
VERIFY_TOLERANCE = 1e-9


def simulation_settings(traj: Trajectory) -> dict:
    """The keywords of :func:`arm26.simulate` recorded in ``traj.meta`` (rtol, timestep,
    sample_dt, time_cap, settle_speed, settle_hold, start_window, muscle_forces)."""
    import inspect

    from .. import sim

    params = inspect.signature(sim.simulate).parameters
    return sim.recorded_settings({k: v for k, v in (traj.meta or {}).items()
                                  if k in params and k not in ("model", "u", "duration")})


def resimulate(model: ArmModel, traj: Trajectory) -> Trajectory:
    """The episode of ``traj`` simulated again: same model, u, duration and settings."""
    from .. import sim

    return sim.simulate(model, traj.u, duration=traj.duration, **simulation_settings(traj))


def array_differences(stored: Trajectory, fresh: Trajectory
                      ) -> dict[str, tuple[float, float]] | tuple[float, str]:
    """Per stored array, ``(largest absolute difference, precision)`` between a stored
    trajectory and a full-resolution one: the muscle arrays at the stored rows; NaN equals NaN;
    precision is 0 for an array stored exactly, the rounding bound of
    ``meta["muscle_precision"]`` for the muscle arrays of a "viewing" file (their samples
    that are not stored, NaN, are not compared; an array not stored at all is left out). When
    shapes, the number of samples or the status differ: ``(inf, what)`` instead."""
    if stored.n != fresh.n:
        return math.inf, f"n ({stored.n} vs {fresh.n} samples)"
    if stored.status != fresh.status:
        return math.inf, f"status ({stored.status!r} vs {fresh.status!r})"
    meta = stored.meta or {}
    out: dict[str, tuple[float, float]] = {}
    for name in [*TIME_SERIES, "u"]:
        p = (meta.get("muscle_precision") or {}).get(name, 0.0) if name in MUSCLE_FIELDS else 0.0
        if p is None:
            continue                                # not recorded
        a, b = np.asarray(getattr(stored, name)), np.asarray(getattr(fresh, name))
        if name in MUSCLE_FIELDS and a.shape[0] != b.shape[0]:
            b = b[::int(meta.get("muscle_every", 1))]
        if a.shape != b.shape:
            return math.inf, f"{name} (shape {a.shape} vs {b.shape})"
        # NaN equals NaN; in an array stored to a precision, NaN is a sample not stored
        same = (a == b) | (np.isnan(a) & (np.isnan(b) | bool(p)))
        d = np.where(same, 0.0, np.abs(a - b))
        out[name] = (float(np.max(np.where(np.isnan(d), np.inf, d), initial=0.0)), float(p))
    return out


def compare_trajectories(stored: Trajectory, fresh: Trajectory) -> tuple[float, str]:
    """(largest absolute difference, where) between a stored trajectory and a full-resolution
    one: every stored array, the muscle arrays at the stored rows; NaN equals NaN; inf when
    shapes, the number of samples or the status differ. For an array stored to a precision p
    (the muscle arrays of a "viewing" file, see :func:`array_differences`) only the part of a
    difference beyond p (and a few units in the last place of the value) counts."""
    diffs = array_differences(stored, fresh)
    if isinstance(diffs, tuple):
        return diffs
    worst, where = 0.0, ""
    for name, (d, p) in diffs.items():
        if p:
            scale = float(np.nanmax(np.abs(getattr(stored, name)), initial=0.0))
            d = max(0.0, d - p - 1e-15 * scale)
        if d > worst:
            worst, where = d, name
    return worst, where


def precision_note(traj: Trajectory) -> str:
    """How the muscle arrays of ``traj`` were compared, for messages."""
    shown = {k: p for k, p in ((traj.meta or {}).get("muscle_precision") or {}).items() if p}
    return "; muscle arrays at their stored precision " + ", ".join(
        f"{k} {p:g}" for k, p in shown.items()) if shown else ""
