"""What every module of the recording package shares: the format's names and constants, the
error type, and the JSON conventions of the metadata and the JSON channels."""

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
FORMAT = "arm26.run/5"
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
#: Rate of the stored muscle arrays [Hz]: every muscle_every-th sample (5 at 2 ms).
MUSCLE_RATE = 100.0
#: Rate of /arm26/state [Hz] (every k-th sample, k = round(1/(rate dt)), and the last).
VIEW_RATE = 50.0
#: /tf holds every this many-th /arm26/state sample (and the last): 25 Hz.
TF_EVERY = 2
#: Pause between consecutive episodes on the file's timeline [s].
EPISODE_GAP = 0.5
GAP_NS = int(round(EPISODE_GAP * 1e9))
#: Stored at every sample, exactly: what every cost, constraint and measure reads.
FULL_RATE_FIELDS = ("q", "qd", "qdd", "hand", "hand_vel", "tau")
#: The per-muscle arrays: at MUSCLE_RATE (every ``muscle_every``-th sample from t = 0).
MUSCLE_FIELDS = ("gamma", "act", "l_ce", "v_ce", "l_mtu", "f_mtu")
#: Where a run file keeps the muscle arrays (RunWriter's ``muscle_series``).
MUSCLE_SERIES = ("viewing", "exact")
#: The muscle arrays of a "viewing" file, rounded to these decimals (SI units); the others
#: are not stored (NaN when read).
MUSCLE_DECIMALS = {"gamma": 5, "act": 5, "l_ce": 5, "f_mtu": 1}
#: ... so each is within half a unit of its last decimal; None: not stored.
VIEW_PRECISION: dict[str, float | None] = {
    f: (0.5 * 10.0 ** -MUSCLE_DECIMALS[f] if f in MUSCLE_DECIMALS else None)
    for f in MUSCLE_FIELDS}


class RecordingError(ValueError):
    """A run file that is not MCAP, is corrupted, or is not an arm26 run file."""


def check_muscle_series(muscle_series: str) -> None:
    if muscle_series not in MUSCLE_SERIES:
        raise ValueError(f"muscle_series must be one of {MUSCLE_SERIES}, got "
                         f"{muscle_series!r}")


def muscle_every(sample_dt: float) -> int:
    """Row step of the stored muscle arrays: samples at :data:`MUSCLE_RATE` (5 at 2 ms)."""
    return max(1, int(round(1.0 / (MUSCLE_RATE * sample_dt)))) if sample_dt > 0 else 1


def muscle_time(traj: Trajectory) -> np.ndarray:
    """Sample times of the muscle arrays of ``traj``: ``traj.t[::traj.meta["muscle_every"]]``
    for a trajectory read from a run file, ``traj.t`` for a full-resolution one."""
    if traj.act.shape[0] == traj.n:
        return traj.t
    k = int((traj.meta or {}).get("muscle_every", 1))
    return traj.t[::k][:traj.act.shape[0]]


# --------------------------------------------------------------------------- JSON
_NONFINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def _plain(obj: Any, strings: bool = True) -> Any:
    """``obj`` as plain JSON types (numpy scalars and arrays, tuples, paths converted); with
    ``strings`` non-finite floats become "NaN"/"Infinity"/"-Infinity"."""
    if isinstance(obj, float | np.floating):
        x = float(obj)
        return x if math.isfinite(x) or not strings else json.dumps(x)
    if obj is None or isinstance(obj, str | bool | int):
        return obj
    if isinstance(obj, np.generic):                 # numpy bool and integer scalars
        return obj.item()
    if isinstance(obj, np.ndarray | list | tuple):
        return [_plain(x, strings) for x in obj]
    if isinstance(obj, Mapping):
        return {str(k): _plain(v, strings) for k, v in obj.items()}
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


_KINDS = {"number": (int, float), "integer": (int,), "string": (str,), "boolean": (bool,)}


def _fits(v: Any, schema: dict | None) -> bool:
    """Whether a JavaScript viewer holds v exactly (no null, finite floats, integers within
    2^53) and v is what the typed schema field, if any, describes."""
    t = (schema or {}).get("type")
    if isinstance(v, list):
        return t in (None, "array") and all(_fits(x, (schema or {}).get("items")) for x in v)
    if v is None or isinstance(v, float) and not math.isfinite(v) or (
            isinstance(v, int) and abs(v) > 2 ** 53):
        return False
    return t is None or isinstance(v, _KINDS.get(t, ())) and isinstance(v, bool) == (
        t == "boolean")


def _split(obj: dict, path: str, out: list[str], props: dict) -> dict:
    """``obj`` without the values :func:`_fits` refuses, which go to ``out``."""
    clean = {}
    for k, v in obj.items():
        field = props.get(k) or {}
        at = f"{path}/{k.replace('~', '~0').replace('/', '~1')}"       # a JSON pointer
        if isinstance(v, dict) and field.get("type", "object") == "object":
            clean[k] = _split(v, at, out, field.get("properties", {}))
        elif _fits(v, field):
            clean[k] = v
        else:
            out.append(f"{at} {json.dumps(v, separators=(',', ':'))}")
    return clean


def message_json(obj: Mapping, schema: dict | None = None) -> bytes:
    """A JSON channel's message: strict JSON of ``obj`` that validates against ``schema``:
    every value the schema's typed field does not describe, or a JavaScript viewer would not
    hold exactly (a non-finite float, an integer beyond 2^53, null, or a list holding one) is
    left out of its object and listed in ``"literals"`` as ``"<JSON pointer> <Python JSON
    text>"``; :func:`message_value` restores them."""
    extra: list[str] = []
    clean = _split(_plain(obj, strings=False), "", extra, (schema or {}).get("properties", {}))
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
def _git(*args: str) -> str | None:
    """Output of a git command in the checkout holding this package, None if it fails."""
    try:
        r = subprocess.run(["git", "-C", str(Path(__file__).resolve().parents[2]), *args],
                           capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def environment() -> dict[str, str]:
    """Versions and provenance recorded with every run (MCAP metadata ``arm26.environment``)."""
    from importlib.metadata import version

    from .. import __version__

    env = {"arm26_version": __version__,
           **{f"{d}_version": version(d) for d in ("mujoco", "numpy", "scipy", "mcap", "pcodec")},
           "python_version": platform.python_version(), "platform": platform.platform(),
           "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    commit = _git("rev-parse", "HEAD")
    if commit:
        dirty = _git("status", "--porcelain", "--untracked-files=no")
        env.update(git_commit=commit, **({} if dirty is None else {
            "git_dirty": "true" if dirty else "false"}))
    return env
