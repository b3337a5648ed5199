"""What every module of the recording package shares: the format's names and constants, the
error type, and the JSON conventions of the JSON channels."""

from __future__ import annotations

import json
import math
import platform
import subprocess
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..trajectory import Trajectory

#: Format identifier stored in the metadata; bump on an incompatible change.
FORMAT = "arm26.run/4"
TOPIC_RUN = "/arm26/run"
TOPIC_EPISODE = "/arm26/episode"
TOPIC_TRAJECTORY = "/arm26/trajectory"
TOPIC_SCENE = "/arm26/scene"
TOPIC_STATE = "/arm26/state"
TOPIC_TF = "/tf"
#: Message (and schema) encoding of the lossless trajectory channel: custom, so "x-" prefixed
#: as the MCAP specification asks.
TRAJECTORY_ENCODING = "x-arm26-columns"
MODEL_ATTACHMENT = "model.xml"
#: Rate of the viewing channels [Hz] (every k-th trajectory sample, k = round(1/(rate dt))).
VIEW_RATE = 100.0
#: /tf holds every this many-th viewing sample (and the last): 50 Hz.
TF_EVERY = 2
#: Pause between consecutive episodes on the file's timeline [s].
EPISODE_GAP = 0.5
GAP_NS = int(round(EPISODE_GAP * 1e9))
#: Stored at every sample, exactly: what every cost, constraint and measure reads.
FULL_RATE_FIELDS = ("q", "qd", "qdd", "hand", "hand_vel", "tau")
#: The per-muscle arrays: at the viewing rate (every ``muscle_every``-th sample from t = 0).
MUSCLE_FIELDS = ("gamma", "act", "l_ce", "v_ce", "l_mtu", "f_mtu")
#: Where a run file keeps the muscle arrays (RunWriter's ``muscle_series``).
MUSCLE_SERIES = ("viewing", "exact")
#: Decimals of the viewing channels' numbers (SI units), chosen near what a plot or the 3D
#: view can show; the muscle values double as the muscle arrays of a "viewing" file.
DECIMALS = {"episode": 0, "t": 3, "q": 4, "qd": 2, "tau": 2, "pos": 4, "speed": 5, "u": 6,
            "gamma": 5, "act": 5, "l_ce": 5, "f_mtu": 1, "time": 0, "trans": 5, "rot": 4}
#: The muscle arrays of a "viewing" file: the largest rounding error of each (half a unit of
#: its last decimal in /arm26/state); None: not in the viewing channel (NaN when read).
VIEW_PRECISION: dict[str, float | None] = {
    f: (0.5 * 10.0 ** -DECIMALS[f] if f in DECIMALS else None) for f in MUSCLE_FIELDS}


class RecordingError(ValueError):
    """A run file that is not MCAP, is corrupted, or is not an arm26 run file."""


def muscle_every(sample_dt: float) -> int:
    """Row step of the stored muscle series: samples at :data:`VIEW_RATE` (5 at 2 ms)."""
    return max(1, int(round(1.0 / (VIEW_RATE * sample_dt)))) if sample_dt > 0 else 1


def muscle_time(traj: Trajectory) -> np.ndarray:
    """Sample times of the muscle arrays of ``traj``: ``traj.t[::traj.meta["muscle_every"]]``
    for a trajectory read from a run file, ``traj.t`` for a full-resolution one."""
    k = int(traj.meta.get("muscle_every", 1)) if traj.meta else 1
    if traj.act.shape[0] == traj.n:
        return traj.t
    return traj.t[::k][:traj.act.shape[0]]


# --------------------------------------------------------------------------- JSON
_NONFINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def _plain(obj: Any, strings: bool = True) -> Any:
    """``obj`` as plain JSON types (numpy scalars and arrays, tuples, paths converted); with
    ``strings`` non-finite floats become "NaN"/"Infinity"/"-Infinity"."""
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, float | np.floating):
        x = float(obj)
        if math.isfinite(x) or not strings:
            return x
        return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")
    if isinstance(obj, int | np.integer):
        return int(obj)
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist(), strings)
    if isinstance(obj, Mapping):
        return {str(k): _plain(v, strings) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(x, strings) for x in obj]
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot record a value of type {type(obj).__name__}: {obj!r}")


def _unplain(obj: Any) -> Any:
    """Inverse of :func:`_plain` for the non-finite float strings."""
    if isinstance(obj, str):
        return _NONFINITE.get(obj, obj)
    if isinstance(obj, list):
        return [_unplain(x) for x in obj]
    if isinstance(obj, dict):
        return {k: _unplain(v) for k, v in obj.items()}
    return obj


def _dumps(obj: Any) -> str:
    """Strict, compact JSON (floats with repr: exact float64 round trip; non-finite floats as
    the strings of :func:`_plain`): the metadata's JSON text."""
    return json.dumps(_plain(obj), separators=(",", ":"), allow_nan=False)


def _viewer_safe(v: Any) -> bool:
    """Whether v fits a typed schema field and a JSON viewer holds it exactly: not null, finite
    floats, integers within 2^53."""
    if v is None:
        return False
    if isinstance(v, float):
        return math.isfinite(v)
    if isinstance(v, int) and not isinstance(v, bool):
        return abs(v) <= 2 ** 53
    if isinstance(v, list):
        return all(_viewer_safe(x) for x in v)
    return True


def _pointer(path: str, key: str) -> str:
    return f"{path}/{key.replace('~', '~0').replace('/', '~1')}"


def _fits(v: Any, schema: dict) -> bool:
    """Whether v is what the typed schema field describes, exactly for a JSON viewer."""
    t = schema.get("type")
    if t == "array":
        return isinstance(v, list) and all(_fits(x, schema.get("items", {})) for x in v)
    if t in ("number", "integer"):
        return (_viewer_safe(v) and isinstance(v, int | float) and not isinstance(v, bool)
                and (t == "number" or isinstance(v, int)))
    return isinstance(v, {"string": str, "boolean": bool}.get(t, object)) and v is not None


def _split(obj: Mapping, path: str, out: list[str], props: dict) -> dict:
    clean = {}
    for k, v in obj.items():
        k = str(k)
        field = props.get(k)
        if isinstance(v, Mapping) and (field or {}).get("type", "object") == "object":
            clean[k] = _split(v, _pointer(path, k), out, (field or {}).get("properties", {}))
            continue
        if not isinstance(v, str | float | bool | int | type(None)):
            v = _plain(v, strings=False)
        if _fits(v, field) if field else _viewer_safe(v):
            clean[k] = v
        else:
            out.append(f"{_pointer(path, k)} {json.dumps(v, separators=(',', ':'))}")
    return clean


def message_json(obj: Mapping, schema: dict | None = None) -> bytes:
    """A JSON channel's message: strict JSON of ``obj`` that validates against ``schema``:
    every value the schema's typed field does not describe, or a JavaScript viewer would not
    hold exactly (a non-finite float, an integer beyond 2^53, null, or a list holding one) is
    left out of its object and listed in ``"literals"`` as ``"<JSON pointer> <Python JSON
    text>"``; :func:`message_value` restores them."""
    extra: list[str] = []
    clean = _split(obj, "", extra, (schema or {}).get("properties", {}))
    if extra:
        clean["literals"] = extra
    return json.dumps(clean, separators=(",", ":"), allow_nan=False).encode()


def message_value(data: bytes | str) -> dict:
    """The inverse of :func:`message_json`."""
    obj = json.loads(data)
    for entry in obj.pop("literals", ()):
        pointer, text = entry.split(" ", 1)
        keys = [k.replace("~1", "/").replace("~0", "~") for k in pointer.split("/")[1:]]
        node = obj
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = json.loads(text)
    return obj


# --------------------------------------------------------------------------- environment
def _git_commit() -> dict[str, str]:
    """Commit and dirty flag of the checkout holding this package, if it is one."""
    root = Path(__file__).resolve().parents[2]
    out: dict[str, str] = {}
    try:
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                           text=True, timeout=5)
        if r.returncode == 0:
            out["git_commit"] = r.stdout.strip()
            r = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=5)
            if r.returncode == 0:
                out["git_dirty"] = "true" if r.stdout.strip() else "false"
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def environment() -> dict[str, str]:
    """Versions and provenance recorded with every run (MCAP metadata ``arm26.environment``)."""
    from importlib.metadata import PackageNotFoundError, version

    import mujoco
    import scipy

    from .. import __version__

    def dist(name: str) -> str:
        try:
            return version(name)
        except PackageNotFoundError:  # pragma: no cover
            return "unknown"

    env = {"arm26_version": __version__, "mujoco_version": mujoco.__version__,
           "numpy_version": np.__version__, "scipy_version": str(scipy.__version__),
           "mcap_version": dist("mcap"), "pcodec_version": dist("pcodec"),
           "python_version": platform.python_version(), "platform": platform.platform(),
           "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    env.update(_git_commit())
    return env
