# The format-3 recorder (arm26.run/3) as it was before issue 13, kept as the baseline of
# tools/compare_recording.py (run with tools/ on sys.path). Not part of the package.
"""One MCAP file per optimisation run: writer, reader, resume (docs/recording.md).

A run file (format ``arm26.run/3``) holds

* MCAP metadata ``arm26.config`` (the run configuration, as given), ``arm26.environment``
  (package, MuJoCo, numpy, Python versions, git commit), ``arm26.model`` (SHA-256 of the MJCF,
  muscle and joint names), ``arm26.recording`` (where the muscle arrays are kept) and, after a
  resume, one ``arm26.resume`` record per resume;
* the exact MJCF as the attachment ``model.xml``;
* per episode, in one chunk, the trajectory (``/arm26/trajectory``: the arrays of the
  :class:`~arm26.trajectory.Trajectory` as predicted, zigzag-coded byte planes behind a JSON
  header; q, qd, qdd, hand, hand_vel, tau exact at every sample, which is all any cost or
  measure reads, t implicit; with ``muscle_series="exact"`` also the per-muscle arrays exact
  at 100 Hz); in a second chunk a ``foxglove.SceneUpdate`` (``/arm26/scene``), the 100 Hz
  viewing channel ``/arm26/state`` (joint angles, velocities and torques, hand position and
  speed, per-muscle u, gamma, a, l_CE, F_MTU; JSON; with the default ``muscle_series=
  "viewing"`` the only copy of the muscle arrays, read back at :data:`VIEW_PRECISION`) and
  ``/tf`` (``foxglove.FrameTransforms``, 50 Hz); then, in a chunk of its own, the episode
  summary (``/arm26/episode``, JSON);
* episodes laid one after another on the file's timeline (episode k starts where k-1 ended plus
  :data:`EPISODE_GAP`).

Crash safety: every episode's chunks are written and flushed before
:meth:`RunWriter.write_episode` returns (``fdatasync``-ed in the background at most
:data:`SYNC_INTERVAL` later), and the summary goes last, so a run killed at any moment loses
at most the episode in flight. :func:`read_run` indexes the file itself (it needs no MCAP
footer or summary section), reads a cut-short file up to its last complete episode with a
warning, and raises :class:`RecordingError` for anything that is not an intact arm26 run file.
:meth:`RunWriter.resume` rewrites the complete episodes of such a file into a fresh one,
atomically replaces the original and continues appending.

``run.trajectory(i, full=True)`` re-simulates an episode from the embedded MJCF, the logged u
and settings, checks it against every stored array and returns it at full resolution.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import platform
import struct
import subprocess
import time
import warnings
import zlib
from collections.abc import Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numba
import numpy as np
import schemas_v3_baseline as schemas  # tools/: run with tools on sys.path
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from arm26.model import ArmModel, load_model_from_string
from arm26.trajectory import TIME_SERIES, Trajectory

__all__ = ["RecordingError", "RunWriter", "Run", "read_run", "encode_trajectory",
           "decode_trajectory", "muscle_time", "muscle_every", "resimulate",
           "compare_trajectories", "array_differences", "simulation_settings", "FORMAT",
           "EPISODE_GAP", "VIEW_RATE", "VIEW_PRECISION", "FULL_RATE_FIELDS", "MUSCLE_FIELDS",
           "MUSCLE_SERIES", "VERIFY_TOLERANCE"]

#: Format identifier stored in the metadata; bump on an incompatible change.
FORMAT = "arm26.run/3"
TOPIC_RUN = "/arm26/run"
TOPIC_EPISODE = "/arm26/episode"
TOPIC_TRAJECTORY = "/arm26/trajectory"
TOPIC_SCENE = "/arm26/scene"
TOPIC_STATE = "/arm26/state"
TOPIC_TF = "/tf"
#: Rate of the viewing channels [Hz] (every k-th trajectory sample, k = round(1/(rate dt))).
VIEW_RATE = 100.0
#: Pause between consecutive episodes on the file's timeline [s].
EPISODE_GAP = 0.5
MODEL_ATTACHMENT = "model.xml"
#: Message encoding (and schema encoding) of the lossless trajectory channel.
TRAJECTORY_ENCODING = "arm26.columns"
TRAJECTORY_MAGIC = b"ARM26TRJ"
_GAP_NS = int(round(EPISODE_GAP * 1e9))
_MCAP_MAGIC = b"\x89MCAP0\r\n"
# MCAP opcodes (mcap.dev/spec)
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 1, 2, 3, 4, 5, 6
_OP_MESSAGE_INDEX, _OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 7, 9, 12, 15
_NONFINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}
#: zstd level of the chunks: the viewing channels' JSON compresses best at level 1 of the
#: fast levels (levels 2-7 do worse, 8+ cost ~3 ms per episode); the trajectory's byte planes
#: gain 0.5 % at levels 4-9, for 0.3-0.8 ms more.
ZSTD_LEVEL = 1
ZSTD_LEVEL_TRAJECTORY = 1
#: Seconds between the background fdatasyncs of a run file (RunWriter's ``sync_interval``):
#: syncing every episode cost ~0.3 ms of CPU per episode (1 % of a run) for power-loss safety
#: of one episode instead of one second's worth; a kill of the process loses nothing either way.
SYNC_INTERVAL = 1.0


class RecordingError(ValueError):
    """A run file that is not MCAP, is corrupted, or is not an arm26 run file."""


# =========================================================================== JSON helpers
def _plain(obj: Any) -> Any:
    """``obj`` as plain JSON types; non-finite floats become "NaN"/"Infinity"/"-Infinity"."""
    if isinstance(obj, float | np.floating):
        x = float(obj)
        if math.isfinite(x):
            return x
        return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, np.ndarray):
        return [_plain(x) for x in obj.tolist()]
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(x) for x in obj]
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
    """Strict, compact JSON (floats written with repr: exact float64 round trip)."""
    try:                   # plain JSON types already (the common case): no conversion pass
        return json.dumps(obj, separators=(",", ":"), allow_nan=False,
                          default=_not_plain)
    except (ValueError, TypeError, _NotPlain):
        return json.dumps(_plain(obj), separators=(",", ":"), allow_nan=False)


class _NotPlain(Exception):
    pass


def _not_plain(obj: Any) -> Any:
    raise _NotPlain


# =========================================================================== compiled kernels
# The per-episode hot paths of the writer, compiled once (cached on disk like arm26.muscle).
# The reader decodes with plain numpy (an independent implementation: round-trip tests check
# one against the other).
@numba.njit(cache=True, error_model="numpy")
def _difference_shuffle(y, order: int, out: np.ndarray, base: int) -> None:  # pragma: no cover
    """Difference the int64 series y ``order`` times in place, zig-zag it and write its bytes
    shuffled (byte b of every value together) to out[base:base + 8 n]."""
    n = y.shape[0]
    for _ in range(order):
        for i in range(n - 1, 0, -1):
            y[i] = y[i] - y[i - 1]
    for i in range(n):
        c = y[i]
        z = np.uint64((c << 1) ^ (c >> 63))
        for b in range(8):
            out[base + b * n + i] = np.uint8(z & np.uint64(0xFF))
            z >>= np.uint64(8)


@numba.njit(cache=True, error_model="numpy")
def _encode_series(x: np.ndarray, order: int, out: np.ndarray,
                   offset: int) -> None:  # pragma: no cover
    """delta-zigzag-shuffle of the int64 view x (n, k) of a time-first array into out[offset:].

    Per series r (column of x): ``order`` times y[i] <- y[i] - y[i-1] (i >= 1) modulo 2**64,
    zigzag, and the 8 bytes of each value into 8 planes of n bytes, least significant first,
    at out[offset + (8 r + b) n + i].
    """
    n, k = x.shape
    y = np.empty(n, dtype=np.int64)
    for r in range(k):
        for i in range(n):
            y[i] = x[i, r]
        _difference_shuffle(y, order, out, offset + 8 * r * n)


@numba.njit(cache=True, error_model="numpy")
def _encode_predicted(a, p, order: int, out: np.ndarray, offset: int) -> None:  # pragma: no cover
    """:func:`_encode_series` of the residuals of a prediction: a and p are the int64 views of
    float64 (n, k) arrays (value, prediction); the series encoded is o(a) - o(p) (modulo
    2**64), o the bit pattern ordered like the floats (:func:`_ordered`)."""
    n, k = a.shape
    y = np.empty(n, dtype=np.int64)
    off = np.int64(0x7FFFFFFFFFFFFFFF)
    for r in range(k):
        for i in range(n):
            x, q = a[i, r], p[i, r]
            y[i] = (x ^ ((x >> 63) & off)) - (q ^ ((q >> 63) & off))
        _difference_shuffle(y, order, out, offset + 8 * r * n)


def _emit_residuals(resid, order: int, out: np.ndarray, offset: int) -> None:
    """Encode a column's residuals into out[offset:]: an int64 (n, k) array (differences of
    the values themselves) or ``(values, prediction)`` float64 arrays."""
    if isinstance(resid, tuple):
        a, p = (np.ascontiguousarray(x, dtype=np.float64) for x in resid)
        _encode_predicted(a.view(np.int64), p.view(np.int64), order, out, offset)
    else:
        _encode_series(resid, order, out, offset)


@numba.njit(cache=True, error_model="numpy")
def _put_number(row, end, a, d, neg) -> None:  # pragma: no cover
    """Write the fixed-point number a / 10**d (a >= 0; "-" first if neg) so that it ends just
    before row[end]."""
    j = end - 1
    a = np.uint64(a)          # unsigned: division by 10 compiles to a multiply and a shift
    ten = np.uint64(10)
    for _ in range(d):                            # the d decimals, then the integer digits
        row[j] = np.uint8(48 + a % ten)
        a //= ten
        j -= 1
    if d:
        row[j] = 46                               # "."
        j -= 1
    while True:
        row[j] = np.uint8(48 + a % ten)
        a //= ten
        j -= 1
        if a == 0:
            break
    if neg:
        row[j] = 45                               # "-"


@numba.njit(cache=True, error_model="numpy")
def _number_width(a, d, neg) -> int:  # pragma: no cover
    digits = 1
    while a >= 10:
        a //= 10
        digits += 1
    return max(digits, d + 1) + (1 if d else 0) + (1 if neg else 0)


@numba.njit(cache=True, error_model="numpy")
def _json_layout(X, cols, scales, decs, lit, lit_off):  # pragma: no cover
    """The layout of JSON rows (see :func:`_json_fill`): literal text lit[lit_off[s]:
    lit_off[s + 1]] before slot s (and after the last one), slot s the number X[i, cols[s]]
    rounded to decs[s] decimals. A slot equal in every row is written once, shortest (no
    trailing zeros), into the row template; the others are fixed-width fields, right-aligned
    and space-padded. Returns the slots' values as fixed-point integers, which are constant,
    their positions and widths, and the template row."""
    n, ns = X.shape[0], cols.shape[0]
    V = np.empty((n, ns), dtype=np.int64)
    const = np.ones(ns, dtype=np.bool_)
    kmax = np.zeros(ns, dtype=np.int64)
    neg = np.zeros(ns, dtype=np.bool_)
    for s in range(ns):
        c, sc = cols[s], scales[s]
        for i in range(n):
            v = np.int64(np.rint(X[i, c] * sc))
            V[i, s] = v
            if v != V[0, s]:
                const[s] = False
            if v < 0:
                neg[s] = True
                v = -v
            if v > kmax[s]:
                kmax[s] = v
    width = np.empty(ns, dtype=np.int64)
    pos = np.empty(ns, dtype=np.int64)
    cval = np.zeros(ns, dtype=np.int64)          # a constant slot: digits and decimals kept
    cdec = np.zeros(ns, dtype=np.int64)
    at = 0
    for s in range(ns):
        at += lit_off[s + 1] - lit_off[s]
        pos[s] = at
        if const[s]:
            a, d = abs(V[0, s]), decs[s]
            while d > 0 and a % 10 == 0:
                a //= 10
                d -= 1
            cval[s], cdec[s] = a, d
            width[s] = _number_width(a, d, V[0, s] < 0)
        else:
            width[s] = _number_width(kmax[s], decs[s], neg[s])
        at += width[s]
    at += lit_off[ns + 1] - lit_off[ns]
    template = np.empty(at, dtype=np.uint8)
    j = 0
    for s in range(ns + 1):
        for k in range(lit_off[s], lit_off[s + 1]):
            template[j] = lit[k]
            j += 1
        if s < ns:
            if const[s]:
                _put_number(template, j + width[s], cval[s], cdec[s], V[0, s] < 0)
            else:
                template[j:j + width[s]] = 32
            j += width[s]
    return V, const, pos, width, template


@numba.njit(cache=True, error_model="numpy")
def _json_fill(out, template, V, const, pos, width, decs) -> None:  # pragma: no cover
    """out[i] = the JSON text of row i (out: (n, len(template)), may be a strided view)."""
    n, ns = V.shape
    for i in range(n):
        row = out[i]
        row[:] = template
        for s in range(ns):
            if not const[s]:
                v = V[i, s]
                _put_number(row, pos[s] + width[s], abs(v), decs[s], v < 0)


@numba.njit(cache=True, error_model="numpy")
def _rows_ok(X, lim):  # pragma: no cover
    """Rows of X whose values are all finite and |X[i, c]| < lim[c]."""
    n, k = X.shape
    ok = np.ones(n, dtype=np.bool_)
    for i in range(n):
        for c in range(k):
            x = X[i, c]
            if not abs(x) < lim[c]:              # False for NaN
                ok[i] = False
                break
    return ok


@numba.njit(cache=True, error_model="numpy")
def _state_matrix(X, idx, episode, t, arrays, u) -> None:  # pragma: no cover
    """X[r] = the numbers of /arm26/state at sample idx[r], in layout order. ``arrays`` holds
    the (n, k) series q, qd, tau, hand, hand_vel, gamma, act, l_ce, f_mtu; the row is episode,
    t, q, qd, tau, hand, the hand speed |hand_vel|, u, gamma, act, l_ce, f_mtu."""
    for r in range(idx.shape[0]):
        i = idx[r]
        X[r, 0] = episode
        X[r, 1] = t[i]
        c = 2
        for a in arrays[:4]:
            for k in range(a.shape[1]):
                X[r, c] = a[i, k]
                c += 1
        hv = arrays[4]
        X[r, c] = np.hypot(hv[i, 0], hv[i, 1])
        c += 1
        for k in range(u.shape[0]):
            X[r, c] = u[k]
            c += 1
        for a in arrays[5:]:
            for k in range(a.shape[1]):
                X[r, c] = a[i, k]
                c += 1


@numba.njit(cache=True, error_model="numpy")
def _tf_matrix(out, q, stamps, joint, pos, quat, jpos, axis, ref) -> None:  # pragma: no cover
    """out[r] = sec, nsec of stamps[r], then per frame f translation (3) and rotation (x, y, z,
    w) relative to its parent at joint angles q[r] (n, n_joints): the operations of
    :meth:`_Viewer.frame_poses` on scalars (joint[f] < 0: a fixed frame)."""
    for r in range(q.shape[0]):
        out[r, 0] = stamps[r] // 1_000_000_000
        out[r, 1] = stamps[r] % 1_000_000_000
        for f in range(joint.shape[0]):
            c = 2 + 7 * f
            px, py, pz = pos[f, 0], pos[f, 1], pos[f, 2]
            w, x, y, z = quat[f, 0], quat[f, 1], quat[f, 2], quat[f, 3]
            j = joint[f]
            if j >= 0:
                half = 0.5 * (q[r, j] - ref[f])
                cw, sn = np.cos(half), np.sin(half)
                a0, a1, a2, a3 = cw, sn * axis[f, 0], sn * axis[f, 1], sn * axis[f, 2]
                # quat * (a0, a1, a2, a3)
                rw = a0 * w - a1 * x - a2 * y - a3 * z
                rx = a0 * x + a1 * w - a2 * z + a3 * y
                ry = a0 * y + a1 * z + a2 * w - a3 * x
                rz = a0 * z - a1 * y + a2 * x + a3 * w
                jx, jy, jz = jpos[f, 0], jpos[f, 1], jpos[f, 2]
                if jx != 0.0 or jy != 0.0 or jz != 0.0:
                    # the body turns about the joint anchor: p = pos + quat (jpos - R jpos)
                    tx = 2.0 * (a2 * jz - a3 * jy)
                    ty = 2.0 * (a3 * jx - a1 * jz)
                    tz = 2.0 * (a1 * jy - a2 * jx)
                    sx = jx - (jx + a0 * tx + (a2 * tz - a3 * ty))
                    sy = jy - (jy + a0 * ty + (a3 * tx - a1 * tz))
                    sz = jz - (jz + a0 * tz + (a1 * ty - a2 * tx))
                    tx = 2.0 * (y * sz - z * sy)
                    ty = 2.0 * (z * sx - x * sz)
                    tz = 2.0 * (x * sy - y * sx)
                    px = px + (sx + w * tx + (y * tz - z * ty))
                    py = py + (sy + w * ty + (z * tx - x * tz))
                    pz = pz + (sz + w * tz + (x * ty - y * tx))
                w, x, y, z = rw, rx, ry, rz
            out[r, c], out[r, c + 1], out[r, c + 2] = px, py, pz
            out[r, c + 3], out[r, c + 4], out[r, c + 5], out[r, c + 6] = x, y, z, w


# =========================================================================== trajectory codec
#: Version of the trajectory message written (1: every array at full rate; 2: the muscle
#: arrays at 100 Hz; 3: below: tau predicted by the arm's dynamics, the muscle arrays stored
#: ("exact") or left to the viewing channel ("viewing"), a CRC-32 of the decoded arrays).
TRAJECTORY_VERSION = 3
#: Stored at every sample, losslessly: what every cost, task constraint and movement measure
#: reads (arm26.costs / features, arm26.tasks, arm26.analysis), with ``t`` (implicit,
#: ``t = i * sample_dt``), ``u`` and ``duration``.
FULL_RATE_FIELDS = ("q", "qd", "qdd", "hand", "hand_vel", "tau")
#: The per-muscle arrays: at the viewing rate (every ``muscle_every``-th sample from t = 0),
#: exact float64 in the trajectory message (``muscle_series="exact"``) or, by default, as the
#: viewing channel ``/arm26/state`` shows them (``"viewing"``; see :data:`VIEW_PRECISION`).
MUSCLE_FIELDS = ("gamma", "act", "l_ce", "v_ce", "l_mtu", "f_mtu")
#: Where a run file keeps the muscle arrays (RunWriter's ``muscle_series``).
MUSCLE_SERIES = ("viewing", "exact")
#: Order of the difference predictor per series (measured best at sample_dt = 2 ms; the
#: muscle orders at the 100 Hz grid). Stored per column, so a reader needs no table.
_ORDERS = {"t": 2, "q": 8, "qd": 6, "qdd": 5, "hand": 8, "hand_vel": 6, "tau": 6, "gamma": 8,
           "act": 7, "l_ce": 8, "v_ce": 5, "l_mtu": 7, "f_mtu": 7}
_V1_DELTA_ORDER = 5          # version 1: "delta5z-shuffle"
_FILTERS = ("raw", "shuffle", "delta5z-shuffle", "delta-zigzag-shuffle",
            "integral-zigzag-shuffle", "kinematic-zigzag-shuffle", "dynamic-zigzag-shuffle")
#: meta keys a decoded trajectory gains (not stored as fields: they describe the storage).
_STORAGE_META = ("muscle_every", "muscle_series", "muscle_precision")
_SIGN_OFF = np.int64(0x7FFFFFFFFFFFFFFF)


def muscle_every(sample_dt: float) -> int:
    """Row step of the stored muscle series: samples at :data:`VIEW_RATE` (5 at 2 ms)."""
    return max(1, int(round(1.0 / (VIEW_RATE * sample_dt)))) if sample_dt > 0 else 1


def muscle_time(traj: Trajectory) -> np.ndarray:
    """Sample times of the muscle arrays of ``traj``: ``traj.t[::traj.meta["muscle_every"]]``
    for a trajectory read from a run file, ``traj.t`` for a full-resolution one."""
    k = int(traj.meta.get("muscle_every", 1)) if traj.meta else 1
    rows = traj.act.shape[0]
    if rows == traj.n:
        return traj.t
    return traj.t[::k][:rows]


def _series(a: np.ndarray) -> np.ndarray:
    """(k, n): the k time series of an (n, ...) array, each contiguous."""
    if a.ndim == 0:
        return a.reshape(1, 1)
    k = int(np.prod(a.shape[1:], dtype=np.int64))
    return np.ascontiguousarray(a.reshape(a.shape[0], k).T)


def _planes(x: np.ndarray) -> bytes:
    """Byte planes of each series of x (k, n): per series, itemsize planes of n bytes."""
    k, n = x.shape
    return np.ascontiguousarray(x.view(np.uint8).reshape(k, n, x.dtype.itemsize)
                                .transpose(0, 2, 1)).tobytes()


def _unplanes(buf: bytes, dtype: np.dtype, k: int, n: int) -> np.ndarray:
    b = np.frombuffer(buf, dtype=np.uint8).reshape(k, dtype.itemsize, n)
    return np.ascontiguousarray(b.transpose(0, 2, 1)).view(dtype).reshape(k, n)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    return (z.view(np.uint64) >> np.uint64(1)).view(np.int64) ^ -(z & 1)


def _unpredict(z: np.ndarray, order: int) -> np.ndarray:
    """Series (k, n) from their zigzag-coded residuals (inverse of :func:`_encode_series`)."""
    y = _unzigzag(z)
    for _ in range(order):
        y = np.cumsum(y, axis=1, dtype=np.int64)
    return y


def _ordered(x: np.ndarray) -> np.ndarray:
    """The float64 bit patterns of x as int64 ordered like the floats (an involution)."""
    i = np.ascontiguousarray(x, dtype=np.float64).view(np.int64)
    return i ^ ((i >> 63) & _SIGN_OFF)


# ------------------------------------------------------------------ kinematic predictor
# The hand position and velocity are functions of q and qd. Predicting them from the stored
# joint arrays leaves residuals of a few units in the last place, instead of the ~20 noise bits
# a time predictor leaves. The prediction must come out bit for bit the same wherever a file is
# decoded, so it uses IEEE-754 +, -, * only, one numpy operation at a time (no libm sin/cos,
# no BLAS, no reductions): sin and cos below are a fixed range reduction and Taylor polynomials.
_PIO2_HI = 1.57079632673412561417e+00     # first 33 bits of pi/2
_PIO2_LO = 6.07710050650619224932e-11     # pi/2 - _PIO2_HI
_TWO_OVER_PI = 6.36619772367581382433e-01
_SIN_C = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(1, 10))
_COS_C = tuple((-1.0) ** k / math.factorial(2 * k) for k in range(1, 10))


def _sincos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sin and cos of x to ~1 ulp, reproducible on every IEEE-754 machine (compiled; the same
    operations, so the same bits, as :func:`_sincos_numpy`)."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    sin, cos = np.empty_like(x), np.empty_like(x)
    _sincos_kernel(x.reshape(-1), _SIN_A, _COS_A, sin.reshape(-1), cos.reshape(-1))
    return sin, cos


_SIN_A = np.array(_SIN_C)
_COS_A = np.array(_COS_C)


@numba.njit(cache=True, error_model="numpy")
def _sincos_kernel(x, sa, ca, sin, cos) -> None:  # pragma: no cover
    m = sa.shape[0]
    for i in range(x.shape[0]):
        xi = x[i]
        k = np.rint(xi * _TWO_OVER_PI)
        if not abs(k) < 2.0 ** 20:                          # also maps NaN/inf to 0
            k = 0.0
        r = (xi - k * _PIO2_HI) - k * _PIO2_LO
        r2 = r * r
        ps = sa[m - 1]
        for j in range(m - 2, -1, -1):
            ps = ps * r2 + sa[j]
        s = r + (r * r2) * ps
        pc = ca[m - 1]
        for j in range(m - 2, -1, -1):
            pc = pc * r2 + ca[j]
        co = 1.0 + r2 * pc
        quad = np.int64(k) & 3
        if quad == 0:
            sin[i], cos[i] = s, co
        elif quad == 1:
            sin[i], cos[i] = co, -s
        elif quad == 2:
            sin[i], cos[i] = -s, -co
        else:
            sin[i], cos[i] = -co, s


@np.errstate(invalid="ignore", over="ignore")
def _sincos_numpy(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reference of :func:`_sincos`, one numpy operation at a time."""
    k = np.rint(x * _TWO_OVER_PI)
    k = np.where(np.abs(k) < 2.0 ** 20, k, 0.0)            # also maps NaN/inf to 0
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    r2 = r * r
    ps = np.full_like(r, _SIN_C[-1])
    for c in _SIN_C[-2::-1]:
        ps = ps * r2 + c
    s = r + (r * r2) * ps
    pc = np.full_like(r, _COS_C[-1])
    for c in _COS_C[-2::-1]:
        pc = pc * r2 + c
    co = 1.0 + r2 * pc
    quad = k.astype(np.int64) & 3
    sin = np.where(quad == 0, s, np.where(quad == 1, co, np.where(quad == 2, -s, -co)))
    cos = np.where(quad == 0, co, np.where(quad == 1, -s, np.where(quad == 2, -co, s)))
    return sin, cos


def _kinematics(model: ArmModel) -> dict:
    """The geometry of the kinematic predictor, at the reference posture qpos0: shoulder and
    elbow anchors, hand site (world) and the shared joint axis."""
    import mujoco

    m = model.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, d)

    def vec(v) -> list[float]:
        return [float(x) for x in v]

    return {"axis": vec(d.xaxis[0]), "shoulder": vec(d.xanchor[0]),
            "elbow": vec(d.xanchor[1]), "hand": vec(d.site_xpos[model.hand_site_id]),
            "qref": vec(m.qpos0[:2]), "components": [0, 2]}


def _rotate(axis, v, sin, cos) -> list[np.ndarray]:
    """Rodrigues: the constant 3-vector v turned about the unit axis by the angles (n,)."""
    ax, ay, az = axis
    vx, vy, vz = v
    cx, cy, cz = ay * vz - az * vy, az * vx - ax * vz, ax * vy - ay * vx     # axis x v
    dot = ax * vx + ay * vy + az * vz
    one_c = 1.0 - cos
    return [vx * cos + cx * sin + (ax * dot) * one_c,
            vy * cos + cy * sin + (ay * dot) * one_c,
            vz * cos + cz * sin + (az * dot) * one_c]


@np.errstate(invalid="ignore", over="ignore")
def _predict_hand(kin: dict, q: np.ndarray, qd: np.ndarray | None, sc=None
                  ) -> tuple[np.ndarray, np.ndarray | None]:
    """Predicted hand position (and velocity, given qd) (n, 2) from joint angles q (n, 2).

    ``sc``: ``((sin, cos) of th0, (sin, cos) of th1)`` if already computed (:func:`_arm_angles`;
    the same bits)."""
    axis = [float(x) for x in kin["axis"]]
    ps, pe, ph = (np.array(kin[k], dtype=float) for k in ("shoulder", "elbow", "hand"))
    a = [float(x) for x in pe - ps]
    b = [float(x) for x in ph - pe]
    if sc is None:
        sc = _arm_angles(kin["qref"], q, elbow=False)
    (s0, c0), (s1, c1) = sc[0], sc[1]
    ra = _rotate(axis, a, s0, c0)        # elbow - shoulder
    rb = _rotate(axis, b, s1, c1)        # hand - elbow
    comps = [int(c) for c in kin["components"]]
    hand = np.stack([(float(ps[c]) + ra[c]) + rb[c] for c in comps], axis=1)
    if qd is None:
        return hand, None
    w0 = qd[:, 0]
    w1 = qd[:, 0] + qd[:, 1]
    # v = (w0 axis) x ra + (w1 axis) x rb
    ax, ay, az = axis
    cross = [(lambda r, w: (ay * r[2] - az * r[1]) * w),
             (lambda r, w: (az * r[0] - ax * r[2]) * w),
             (lambda r, w: (ax * r[1] - ay * r[0]) * w)]
    vel = np.stack([cross[c](ra, w0) + cross[c](rb, w1) for c in comps], axis=1)
    return hand, vel


def _arm_angles(qref, q: np.ndarray, elbow: bool = True) -> list[tuple[np.ndarray, np.ndarray]]:
    """(sin, cos) of the upper arm's angle th0 = q0 - qref0, the forearm's th1 = th0 + (q1 -
    qref1) (both from the reference posture) and, with ``elbow``, the elbow angle th2 = q1 -
    qref1; one :func:`_sincos` call for all of them."""
    q0, q1 = (float(x) for x in qref)
    th0 = q[:, 0] - q0
    th2 = q[:, 1] - q1
    th1 = th0 + th2
    n = q.shape[0]
    s, c = _sincos(np.concatenate([th0, th1, th2] if elbow else [th0, th1]))
    return [(s[k * n:(k + 1) * n], c[k * n:(k + 1) * n]) for k in range(3 if elbow else 2)]


# ------------------------------------------------------------------ dynamic predictor
# The net muscle torques tau are, away from the joint limits, the inverse dynamics of the two
# rigid segments: tau = M(q) qdd + c(q, qd) + g(q) (MuJoCo computes qdd from exactly that
# relation, so the prediction is off only by rounding, a few units in the last place of tau;
# at a joint limit the limit's constraint force adds to it and the residual is larger). As for
# the kinematics, the prediction uses IEEE-754 +, -, * and the reproducible sin/cos only, one
# operation at a time, from constants stored in the message header.
_DYNAMICS_KEYS = ("J1", "J2", "K", "AB", "AxB", "Pw", "aPw", "Bw", "aBw")


def _dynamics(model: ArmModel) -> dict | None:
    """Constants of the inverse-dynamics predictor of tau, or None when the model is not two
    hinges in a chain turning about one shared axis (the planar arm).

    With a the unit axis, v' the part of a vector v normal to a, C = (com1 - shoulder)',
    A = (elbow - shoulder)', B = (com2 - elbow)', I_k the inertia of segment k about a through
    its centre of mass, m_k its mass and w = gravity x a (all at the reference posture):
    J1 = m1 |C|^2 + I1 + m2 |A|^2, J2 = m2 |B|^2 + I2, K = m2, AB = A.B, AxB = A.(a x B),
    Pw = P.w and aPw = (a x P).w with P = m1 C + m2 A, Bw = m2 B.w, aBw = m2 (a x B).w.
    """
    import mujoco

    m = model.mj_model
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    if (m.nv != 2 or m.njnt != 2 or m.nbody != 3 or [int(x) for x in m.jnt_type] != [hinge] * 2
            or [int(x) for x in m.jnt_bodyid] != [1, 2]
            or [int(x) for x in m.body_parentid] != [0, 0, 1]):
        return None
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    mujoco.mj_kinematics(m, d)
    a = np.array(d.xaxis[0], dtype=float)
    if not np.allclose(d.xaxis[1], a, rtol=0.0, atol=1e-12):
        return None

    def perp(v):
        return v - np.dot(a, v) * a

    def inertia(b: int) -> float:
        r = d.ximat[b].reshape(3, 3)
        return float(a @ (r @ np.diag(m.body_inertia[b]) @ r.T) @ a)

    s, e = d.xanchor[0].copy(), d.xanchor[1].copy()
    C, A, B = perp(d.xipos[1] - s), perp(e - s), perp(d.xipos[2] - e)
    m1, m2 = float(m.body_mass[1]), float(m.body_mass[2])
    gravity = np.zeros(3) if m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY) \
        else np.array(m.opt.gravity, dtype=float)
    w = np.cross(gravity, a)
    P = m1 * C + m2 * A
    aB = np.cross(a, B)
    out = {"J1": m1 * (C @ C) + inertia(1) + m2 * (A @ A), "J2": m2 * (B @ B) + inertia(2),
           "K": m2, "AB": A @ B, "AxB": A @ aB, "Pw": P @ w, "aPw": np.cross(a, P) @ w,
           "Bw": m2 * (B @ w), "aBw": m2 * (aB @ w)}
    return {**{k: float(v) for k, v in out.items()},
            "qref": [float(x) for x in m.qpos0[:2]]}


@np.errstate(invalid="ignore", over="ignore")
def _predict_tau(dyn: dict, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, sc=None
                 ) -> np.ndarray:
    """Predicted net joint torques (n, 2): M(q) qdd + c(q, qd) + g(q) of the planar two-segment
    arm (constants from :func:`_dynamics`). ``sc``: :func:`_arm_angles` of q, if computed."""
    J1, J2, K, AB, AxB, Pw, aPw, Bw, aBw = (float(dyn[k]) for k in _DYNAMICS_KEYS)
    if sc is None:
        sc = _arm_angles(dyn["qref"], q)
    (s0, c0), (s1, c1), (s2, c2) = sc
    KD = K * (AB * c2 + AxB * s2)                # K a.(R(th2) B): the coupling inertia
    KDp = K * (AxB * c2 - AB * s2)               # its derivative by th2
    M12 = J2 + KD
    M11 = (J1 + J2) + (KD + KD)
    w1, w2 = qd[:, 0], qd[:, 1]
    a1, a2 = qdd[:, 0], qdd[:, 1]
    g2 = -(Bw * c1 + aBw * s1)
    g1 = -(Pw * c0 + aPw * s0) + g2
    t1 = ((M11 * a1 + M12 * a2) + KDp * (w2 * ((w1 + w1) + w2))) + g1
    t2 = ((M12 * a1 + J2 * a2) - KDp * (w1 * w1)) + g2
    return np.stack([t1, t2], axis=1)


def _finite(p: np.ndarray) -> np.ndarray:
    """p with non-finite values replaced by 0 (version 3 predictions: the bits of a NaN that
    arithmetic makes differ between processors, those of 0 do not)."""
    return np.where(np.isfinite(p), p, 0.0)


# ------------------------------------------------------------------ integration predictor
#: Fields predicted by integrating their time derivative: field -> (derivative, delta order of
#: the residual). y[i] is predicted as y[i-1] + h * (Adams-Moulton sum of the derivative at
#: i, i-1, ..., i-5): the joint angles and velocities from the stored velocities and
#: accelerations, l_CE from v_CE (both at the 100 Hz rows).
_INTEGRALS = {"qd": ("qdd", 1), "q": ("qd", 2), "l_ce": ("v_ce", 1)}
#: Weights of f[i], f[i-1], ..., f[i-5] of the 6th-order Adams-Moulton formula.
_AM6 = (475 / 1440, 1427 / 1440, -798 / 1440, 482 / 1440, -173 / 1440, 27 / 1440)
_AM6_A = np.array(_AM6)


def _integral_steps(f: np.ndarray, h: float, weights) -> np.ndarray:
    """h * sum_j w_j f[i - j] for rows i >= len(weights) - 1, the trapezoid rule h (f[i] +
    f[i-1]) / 2 for the rows before, 0 for row 0; one numpy operation at a time (the same bits
    on every IEEE-754 machine)."""
    n = f.shape[0]
    K = len(weights) - 1
    out = np.zeros_like(f)
    m = min(K, n)
    if m > 1:
        out[1:m] = h * (0.5 * f[1:m] + 0.5 * f[:m - 1])
    if n > K:
        acc = weights[0] * f[K:]
        for j in range(1, K + 1):
            acc = acc + weights[j] * f[K - j:n - j]
        out[K:] = h * acc
    return out


@numba.njit(cache=True, error_model="numpy")
def _integral_prediction(a, f, h, w, p) -> None:  # pragma: no cover
    """p[i] = a[i-1] + (the step of :func:`_integral_steps` at i), p[0] = 0: the integration
    predictor, with the same operations in the same order (the same bits)."""
    n, k = a.shape
    K = w.shape[0] - 1
    for c in range(k):
        p[0, c] = 0.0
        for i in range(1, n):
            if i < K:
                st = h * (0.5 * f[i, c] + 0.5 * f[i - 1, c])
            else:
                acc = w[0] * f[i, c]
                for j in range(1, K + 1):
                    acc = acc + w[j] * f[i - j, c]
                st = h * acc
            p[i, c] = a[i - 1, c] + st


@numba.njit(cache=True, error_model="numpy")
def _integrate(r: np.ndarray, steps: np.ndarray, y: np.ndarray) -> None:  # pragma: no cover
    """Inverse of the integration predictor: y[i] (n, k) from the residuals r (k, n) of the
    ordered bit patterns against p[i] = y[i-1] + steps[i] (p[0] = 0). One addition per
    sample, in order; no other floating-point operation."""
    k, n = r.shape
    buf = np.zeros(1, dtype=np.float64)
    bits = buf.view(np.int64)
    off = np.int64(0x7FFFFFFFFFFFFFFF)
    for s in range(k):
        prev = 0.0
        for i in range(n):
            buf[0] = prev + steps[i, s] if i else 0.0
            o = bits[0]
            x = (o ^ ((o >> 63) & off)) + r[s, i]
            bits[0] = x ^ ((x >> 63) & off)
            prev = buf[0]
            y[i, s] = prev


# ------------------------------------------------------------------ encode
def encode_trajectory(traj: Trajectory, index: int = 0, model: ArmModel | None = None, *,
                      muscle_series: str = "exact",
                      muscle_precision: Mapping[str, float | None] | None = None) -> bytes:
    """A Trajectory as one binary message (version 3; layout in docs/recording.md).

    Stored losslessly at every sample: ``q``, ``qd``, ``qdd``, ``hand``, ``hand_vel``, ``tau``
    (:data:`FULL_RATE_FIELDS`; ``t`` is implicit, ``t = i * sample_dt``, unless it is not on
    that grid, then it is stored too); with ``muscle_series="exact"`` the muscle series
    (:data:`MUSCLE_FIELDS`) at every ``muscle_every``-th sample (100 Hz), exact float64 there
    (``"viewing"``: not stored; the message records ``muscle_precision``, the precision of the
    copy a run file's viewing channel holds); ``u``, ``u0`` and every other field exactly. Each
    series is turned into integer residuals of a prediction, zigzag-coded and split into byte
    planes, so that zstd compresses it well; the predictions: differences along time
    (``delta-zigzag-shuffle``), integration of the stored derivative (q from qd, qd from qdd,
    l_CE from v_CE: ``integral-zigzag-shuffle``) and, when ``model`` is given, the arm's
    kinematics for hand and hand_vel (``kinematic-zigzag-shuffle``) and its inverse dynamics
    for tau (``dynamic-zigzag-shuffle``). All exact; a CRC-32 of the arrays checks the decoding.
    """
    return _encode_trajectory_buffer(
        traj, index, 0, _kinematics(model) if model else None, dyn=_dynamics(model) if model
        else None, muscles=muscle_series, precision=muscle_precision).tobytes()


def _muscle_step(traj: Trajectory) -> int:
    """Row step of the muscle arrays to store (they may already be subsampled: a Trajectory
    read from a run file): k > 0 subsample by k, -k already on the grid of step k."""
    n = traj.n
    rows = {np.shape(getattr(traj, f))[0] if np.ndim(getattr(traj, f)) else -1
            for f in MUSCLE_FIELDS}
    if rows == {n}:
        return muscle_every(traj.sample_dt)
    k = int((traj.meta or {}).get("muscle_every", 0))
    if k >= 1 and rows == {len(range(0, n, k))}:
        return -k
    raise ValueError(f"muscle arrays have {sorted(rows)} rows; expected {n} (one per sample) "
                     "or the rows of meta['muscle_every']")


def _is_series(a: np.ndarray) -> bool:
    return a.ndim >= 1 and a.dtype == np.dtype("<f8")


#: A column's predictor: ("delta", order), ("integral", order of the residual's delta) or
#: ("dynamic", order of the residual's delta: tau from the arm's inverse dynamics).
Choice = tuple[str, int]
#: Orders tried by :func:`tune_codec`.
_DELTA_CHOICES = tuple(("delta", k) for k in range(2, 9))
_INTEGRAL_CHOICES = tuple(("integral", k) for k in range(3))
_DYNAMIC_CHOICES = (("dynamic", 0), ("dynamic", 1))
#: Fewest samples a trajectory needs to tune on, and the most it looks at.
_TUNE_MIN_ROWS = 32
_TUNE_MAX_ROWS = 1024
#: RunWriter re-tunes its predictors (:func:`tune_codec`) every this many episodes.
RETUNE_EVERY = 50
#: Fields the kinematic predictor covers (not tuned when it is used).
_KINEMATIC = ("hand", "hand_vel")


def _stored_arrays(traj: Trajectory, muscles: str = "exact"):
    """The arrays as stored (muscle arrays subsampled, or left out with ``muscles="viewing"``;
    t dropped when implicit), their rates, the other fields, the muscle row step, whether t is
    implicit and the number of muscle rows."""
    if muscles not in MUSCLE_SERIES:
        raise ValueError(f"muscle_series must be one of {MUSCLE_SERIES}, got {muscles!r}")
    n = traj.n
    step = _muscle_step(traj)
    every, presampled = abs(step), step < 0
    t_implicit = n == 0 or (traj.sample_dt > 0 and np.array_equal(
        np.asarray(traj.t, dtype=np.float64).view(np.int64),
        (np.arange(n) * float(traj.sample_dt)).view(np.int64)))
    stored: dict[str, np.ndarray] = {}
    rates: dict[str, str] = {}
    scalars, tuples = {}, []
    for f in fields(traj):
        name = f.name
        v = getattr(traj, name)
        if name == "meta" and isinstance(v, dict):
            v = {k: x for k, x in v.items() if k not in _STORAGE_META}
        if not isinstance(v, np.ndarray):
            if isinstance(v, tuple):
                tuples.append(name)
            scalars[name] = v
            continue
        if v.dtype.kind not in "fiub":
            raise TypeError(f"Trajectory.{name}: cannot record dtype {v.dtype}")
        if name == "t" and t_implicit:
            continue
        if name in MUSCLE_FIELDS and muscles == "viewing":
            continue
        a = np.ascontiguousarray(v.astype(v.dtype.newbyteorder("<"), copy=False))
        if name in MUSCLE_FIELDS:
            rates[name] = "muscle"
            if not presampled:
                a = np.ascontiguousarray(a[::every])
        else:
            rates[name] = "full" if name in TIME_SERIES else "static"
        stored[name] = a
    rows = len(range(0, n, every))
    return stored, rates, scalars, tuples, every, t_implicit, rows


def _arm_ok(stored: Mapping[str, np.ndarray], names=("q", "qd")) -> bool:
    """Whether the arrays a predictor of the arm reads are (n, 2) float64 series."""
    n = stored["q"].shape[0] if "q" in stored and stored["q"].ndim else -1
    return all(k in stored and _is_series(stored[k]) and stored[k].shape == (n, 2)
               for k in names)


def _arm_predictions(kin: dict | None, dyn: dict | None, arrays: Mapping[str, np.ndarray],
                     want: tuple[str, ...] = ("hand", "hand_vel", "tau"),
                     finite: bool = True) -> dict[str, np.ndarray]:
    """The kinematic (hand, hand_vel from q, qd) and dynamic (tau from q, qd, qdd) predictions
    of ``want`` the arrays allow, sharing one sin/cos evaluation; non-finite predictions are
    replaced by 0 (``finite``, version 3). Computed by :func:`_arm_kernel`, which does the
    operations of :func:`_predict_hand` and :func:`_predict_tau` in their order (the same
    bits: tested)."""
    out: dict[str, np.ndarray] = {}
    if not _arm_ok(arrays):
        return out
    do_hand = kin is not None and ("hand" in want or "hand_vel" in want)
    do_tau = dyn is not None and "tau" in want and _arm_ok(arrays, ("q", "qd", "qdd"))
    if not (do_hand or do_tau):
        return out
    if do_hand and do_tau and [float(x) for x in dyn["qref"]] != [float(x) for x in
                                                                   kin["qref"]]:
        out.update(_arm_predictions(kin, None, arrays, want, finite))
        out.update(_arm_predictions(None, dyn, arrays, want, finite))
        return out
    q, qd = arrays["q"], arrays["qd"]
    qdd = arrays["qdd"] if do_tau else q
    n = q.shape[0]
    hand, vel, tau = (np.empty((n, 2)) for _ in range(3))
    _arm_kernel(np.ascontiguousarray(q), np.ascontiguousarray(qd), np.ascontiguousarray(qdd),
                _kinematic_constants(kin) if do_hand else np.zeros(28),
                _dynamic_constants(dyn) if do_tau else np.zeros(12), do_hand, do_tau, finite,
                hand, vel, tau)
    if do_hand:
        out["hand"], out["hand_vel"] = hand, vel
    if do_tau:
        out["tau"] = tau
    return out


def _kinematic_constants(kin: dict) -> np.ndarray:
    """The scalars :func:`_predict_hand` computes from ``kin`` before its array operations,
    computed the same way: qref (2), axis (3), shoulder (3), a and b (3 each), axis x a and
    axis x b (3 each), axis_c (a.axis) and axis_c (b.axis) (3 each), components (2)."""
    axis = [float(x) for x in kin["axis"]]
    ps, pe, ph = (np.array(kin[k], dtype=float) for k in ("shoulder", "elbow", "hand"))
    a = [float(x) for x in pe - ps]
    b = [float(x) for x in ph - pe]
    ax, ay, az = axis
    out = [float(x) for x in kin["qref"]] + axis + [float(x) for x in ps]
    for v in (a, b):
        vx, vy, vz = v
        dot = ax * vx + ay * vy + az * vz
        out += [vx, vy, vz]
        out += [ay * vz - az * vy, az * vx - ax * vz, ax * vy - ay * vx]
        out += [ax * dot, ay * dot, az * dot]
    return np.array(out + [float(c) for c in kin["components"]])


def _dynamic_constants(dyn: dict) -> np.ndarray:
    J1, J2, K, AB, AxB, Pw, aPw, Bw, aBw = (float(dyn[k]) for k in _DYNAMICS_KEYS)
    return np.array([float(x) for x in dyn["qref"]] + [J1, J2, K, AB, AxB, Pw, aPw, Bw, aBw,
                                                       J1 + J2])


_S1, _S2, _S3, _S4, _S5, _S6, _S7, _S8, _S9 = _SIN_C
_C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9 = _COS_C


@numba.njit(cache=True, error_model="numpy", inline="always")
def _sincos1(x):  # pragma: no cover
    """One value of :func:`_sincos_kernel` (the same operations, the polynomials unrolled)."""
    k = np.rint(x * _TWO_OVER_PI)
    if not abs(k) < 2.0 ** 20:
        k = 0.0
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    r2 = r * r
    ps = ((((((((_S9 * r2 + _S8) * r2 + _S7) * r2 + _S6) * r2 + _S5) * r2 + _S4) * r2 + _S3)
           * r2 + _S2) * r2 + _S1)
    s = r + (r * r2) * ps
    pc = ((((((((_C9 * r2 + _C8) * r2 + _C7) * r2 + _C6) * r2 + _C5) * r2 + _C4) * r2 + _C3)
           * r2 + _C2) * r2 + _C1)
    co = 1.0 + r2 * pc
    quad = np.int64(k) & 3
    if quad == 0:
        return s, co
    if quad == 1:
        return co, -s
    if quad == 2:
        return -s, -co
    return -co, s


@numba.njit(cache=True, error_model="numpy")
def _arm_kernel(q, qd, qdd, kc, dc, do_hand, do_tau, finite, hand, vel,
                tau) -> None:  # pragma: no cover
    """Per sample, the operations of :func:`_predict_hand` (constants ``kc``:
    :func:`_kinematic_constants`) and :func:`_predict_tau` (``dc``: :func:`_dynamic_constants`)
    in their order, on scalars."""
    qr0, qr1 = (kc[0], kc[1]) if do_hand else (dc[0], dc[1])
    ax, ay, az = kc[2], kc[3], kc[4]
    J2, K, AB, AxB, Pw, aPw, Bw, aBw, J12 = (dc[3], dc[4], dc[5], dc[6], dc[7], dc[8], dc[9],
                                             dc[10], dc[11])     # dc[2], J1, only in J12
    comp0, comp1 = np.int64(kc[26]), np.int64(kc[27])
    for i in range(q.shape[0]):
        th0 = q[i, 0] - qr0
        th2 = q[i, 1] - qr1
        th1 = th0 + th2
        s0, c0 = _sincos1(th0)
        s1, c1 = _sincos1(th1)
        if do_hand:
            o0, o1 = 1.0 - c0, 1.0 - c1
            # ra = R(th0) a, rb = R(th1) b: (v cos + (axis x v) sin) + (axis (v . axis)) (1-cos)
            ra0 = (kc[8] * c0 + kc[11] * s0) + kc[14] * o0
            ra1 = (kc[9] * c0 + kc[12] * s0) + kc[15] * o0
            ra2 = (kc[10] * c0 + kc[13] * s0) + kc[16] * o0
            rb0 = (kc[17] * c1 + kc[20] * s1) + kc[23] * o1
            rb1 = (kc[18] * c1 + kc[21] * s1) + kc[24] * o1
            rb2 = (kc[19] * c1 + kc[22] * s1) + kc[25] * o1
            w0 = qd[i, 0]
            w1 = qd[i, 0] + qd[i, 1]
            for k in range(2):
                c = comp0 if k == 0 else comp1
                if c == 0:
                    h = (kc[5] + ra0) + rb0
                    v = (ay * ra2 - az * ra1) * w0 + (ay * rb2 - az * rb1) * w1
                elif c == 1:
                    h = (kc[6] + ra1) + rb1
                    v = (az * ra0 - ax * ra2) * w0 + (az * rb0 - ax * rb2) * w1
                else:
                    h = (kc[7] + ra2) + rb2
                    v = (ax * ra1 - ay * ra0) * w0 + (ax * rb1 - ay * rb0) * w1
                if finite and not np.isfinite(h):
                    h = 0.0
                if finite and not np.isfinite(v):
                    v = 0.0
                hand[i, k] = h
                vel[i, k] = v
        if do_tau:
            s2, c2 = _sincos1(th2)
            KD = K * (AB * c2 + AxB * s2)
            KDp = K * (AxB * c2 - AB * s2)
            M12 = J2 + KD
            M11 = J12 + (KD + KD)
            w1, w2 = qd[i, 0], qd[i, 1]
            a1, a2 = qdd[i, 0], qdd[i, 1]
            g2 = -(Bw * c1 + aBw * s1)
            g1 = -(Pw * c0 + aPw * s0) + g2
            t1 = ((M11 * a1 + M12 * a2) + KDp * (w2 * ((w1 + w1) + w2))) + g1
            t2 = ((M12 * a1 + J2 * a2) - KDp * (w1 * w1)) + g2
            if finite and not np.isfinite(t1):
                t1 = 0.0
            if finite and not np.isfinite(t2):
                t2 = 0.0
            tau[i, 0] = t1
            tau[i, 1] = t2


def _arm_predictions_numpy(kin, dyn, arrays, want=("hand", "hand_vel", "tau"),
                           finite: bool = True) -> dict[str, np.ndarray]:
    """The reference of :func:`_arm_predictions`: :func:`_predict_hand` and
    :func:`_predict_tau`, one numpy operation at a time."""
    out: dict[str, np.ndarray] = {}
    q, qd = arrays["q"], arrays["qd"]
    if kin is not None and ("hand" in want or "hand_vel" in want):
        out["hand"], out["hand_vel"] = _predict_hand(kin, q, qd)
    if dyn is not None and "tau" in want:
        out["tau"] = _predict_tau(dyn, q, qd, arrays["qdd"])
    return {k: _finite(v) for k, v in out.items()} if finite else out


def _residuals(name: str, choice: Choice, stored: dict[str, np.ndarray], h: float,
               pred: Mapping[str, np.ndarray] | None = None
               ) -> tuple[str, dict, np.ndarray] | None:
    """(filter, header keys, residuals) of a column under a predictor, or None when the
    predictor does not apply (no derivative of the same shape, no prediction); the residuals
    as :func:`_emit_residuals` takes them."""
    a = stored[name]
    kind, order = choice
    if kind == "integral":
        deriv = _INTEGRALS.get(name, ("",))[0]
        f = stored.get(deriv)
        if f is None or f.shape != a.shape or not _is_series(f) or a.ndim != 2:
            return None
        p = np.empty_like(a)
        _integral_prediction(a, f, float(h), _AM6_A, p)
        return ("integral-zigzag-shuffle",
                {"order": order, "derivative": deriv, "h": h, "weights": list(_AM6)}, (a, p))
    if kind == "dynamic":
        p = (pred or {}).get(name)
        if p is None or p.shape != a.shape:
            return None
        return ("dynamic-zigzag-shuffle", {"order": order, "predictor": name}, (a, p))
    k = int(np.prod(a.shape[1:], dtype=np.int64))
    return ("delta-zigzag-shuffle", {"order": min(order, max(a.shape[0] - 1, 0))},
            a.reshape(a.shape[0], k).view(np.int64))


def _row_spacing(traj: Trajectory, rate: str, every: int) -> float:
    return float(traj.sample_dt) * (every if rate == "muscle" else 1)


def tune_codec(traj: Trajectory, skip: tuple[str, ...] = (), dyn: dict | None = None,
               muscles: str = "exact") -> dict[str, Choice]:
    """Per series column of ``traj``, the predictor zstd compresses best: differences of order
    2..8, or (q, qd, l_ce) integration of the stored derivative with residual differences of
    order 0..2, or (tau, given the constants ``dyn`` of :func:`_dynamics`) the arm's inverse
    dynamics with residual differences of order 0..1. Tried for real on the first
    :data:`_TUNE_MAX_ROWS` rows (a few ms); :class:`RunWriter` tunes on its first episode and
    every :data:`RETUNE_EVERY` episodes. Which one wins depends on the simulator (one step per
    sample, or larger steps with dense output). ``muscles="viewing"``: the muscle arrays are
    not stored, so not tuned."""
    stored, rates, _, _, every, _, _ = _stored_arrays(traj, muscles)
    z = zstandard.ZstdCompressor(level=1)
    out: dict[str, Choice] = {}
    stored = {k: v[:_TUNE_MAX_ROWS] if rates[k] != "static" else v for k, v in stored.items()}
    pred = _arm_predictions(None, dyn, stored, ("tau",)) if dyn is not None else {}
    for name, a in stored.items():
        if rates[name] == "static" or not _is_series(a) or a.shape[0] < _TUNE_MIN_ROWS \
                or name in skip:
            continue
        h = _row_spacing(traj, rates[name], every)
        best = None
        for choice in _DELTA_CHOICES + (_INTEGRAL_CHOICES if name in _INTEGRALS else ()) \
                + (_DYNAMIC_CHOICES if name in pred else ()):
            r = _residuals(name, choice, stored, h, pred)
            if r is None:
                continue
            buf = np.empty(a.nbytes, dtype=np.uint8)
            _emit_residuals(r[2], int(r[1]["order"]), buf, 0)
            size = len(z.compress(buf))
            if best is None or size < best[0]:
                best = (size, choice)
        if best is not None:
            out[name] = best[1]
    return out


def _encode_trajectory_buffer(traj: Trajectory, index: int, prefix: int, kin: dict | None,
                              choices: Mapping[str, Choice] | None = None, *,
                              dyn: dict | None = None, muscles: str = "exact",
                              precision: Mapping[str, float | None] | None = None
                              ) -> np.ndarray:
    """The message of :func:`encode_trajectory` as a uint8 array after ``prefix`` free bytes
    (room for the MCAP message record header, so the chunk needs no copy). ``choices``: the
    tuned predictors (None: tune now; missing columns: tau by dynamics when ``dyn`` is given,
    else the default difference orders)."""
    n = traj.n
    stored, rates, scalars, tuples, every, t_implicit, rows = _stored_arrays(traj, muscles)
    if choices is None:
        choices = tune_codec(traj, _KINEMATIC if kin is not None else (), dyn, muscles)
    if dyn is not None and "tau" not in choices:
        choices = {**choices, "tau": ("dynamic", 0)}
    want = (("hand", "hand_vel") if kin is not None else ()) \
        + (("tau",) if choices.get("tau", ("",))[0] == "dynamic" else ())
    pred = _arm_predictions(kin, dyn, stored, want)
    # per column: (filter, extra header keys, residuals (see _emit_residuals) or None)
    plan: dict[str, tuple[str, dict, np.ndarray | None]] = {}
    crc = 0
    for name, a in stored.items():
        crc = zlib.crc32(a.view(np.uint8).reshape(-1), crc)
        if rates[name] == "static" or not _is_series(a):
            plan[name] = ("shuffle" if a.dtype.itemsize > 1 else "raw", {}, None)
        elif name in _KINEMATIC and name in pred and a.shape == pred[name].shape:
            plan[name] = ("kinematic-zigzag-shuffle", {"order": 0, "predictor": name},
                          (a, pred[name]))
        else:
            h = _row_spacing(traj, rates[name], every)
            plan[name] = (_residuals(name, choices.get(name, ("", 0)), stored, h, pred)
                          if name in choices else None) \
                or _residuals(name, ("delta", _ORDERS.get(name, 2)), stored, h)
    columns, offset = [], 0
    for name, a in stored.items():
        filt, extra, _ = plan[name]
        col = {"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "rate": rates[name],
               "filter": filt, "offset": offset, "nbytes": a.nbytes, **extra}
        if name in TIME_SERIES:
            col["unit"] = TIME_SERIES[name][1]
        columns.append(col)
        offset += a.nbytes + (-a.nbytes) % 8
    head_obj = {"version": TRAJECTORY_VERSION, "index": int(index), "n": n,
                "time": "implicit" if t_implicit else "column", "muscle_every": every,
                "muscles": muscles, "muscle_rows": rows, "columns": columns,
                "fields": scalars, "tuple_fields": tuples, "body_nbytes": offset,
                "crc32": crc}
    if muscles == "viewing":
        head_obj["muscle_precision"] = _plain({f: (precision or {}).get(f) for f in
                                               MUSCLE_FIELDS})
    used = {c["filter"] for c in columns}
    if "kinematic-zigzag-shuffle" in used:
        head_obj["kinematics"] = kin
    if "dynamic-zigzag-shuffle" in used:
        head_obj["dynamics"] = dyn
    header = _dumps(head_obj).encode()
    start = len(TRAJECTORY_MAGIC) + 4 + len(header)
    start += (-start) % 8
    buf = np.empty(prefix + start + offset, dtype=np.uint8)
    head = TRAJECTORY_MAGIC + struct.pack("<I", len(header)) + header
    buf[prefix:prefix + len(head)] = np.frombuffer(head, dtype=np.uint8)
    buf[prefix + len(head):prefix + start] = 32          # pad the header with spaces
    body = prefix + start
    for col in columns:
        a = stored[col["name"]]
        filt, extra, resid = plan[col["name"]]
        lo = body + col["offset"]
        buf[lo + a.nbytes:lo + a.nbytes + (-a.nbytes) % 8] = 0
        if resid is not None:
            _emit_residuals(resid, int(extra["order"]), buf, lo)
        elif filt == "shuffle":
            buf[lo:lo + a.nbytes] = np.frombuffer(_planes(_series(a)), dtype=np.uint8)
        else:
            buf[lo:lo + a.nbytes] = np.frombuffer(_series(a).tobytes(), dtype=np.uint8)
    return buf


# ------------------------------------------------------------------ decode
def _trajectory_header(data: bytes) -> tuple[dict, int]:
    if data[:8] != TRAJECTORY_MAGIC:
        raise ValueError("trajectory message lacks the ARM26TRJ magic")
    (hlen,) = struct.unpack_from("<I", data, 8)
    header = json.loads(data[12:12 + hlen])
    start = 12 + hlen
    start += (-start) % 8
    return header, start


def _from_ordered(x: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_ordered` for int64 (k, n): float64 (n, k)."""
    return np.ascontiguousarray((x ^ ((x >> 63) & _SIGN_OFF)).T).view(np.float64)


def decode_trajectory(data: bytes) -> Trajectory:
    """Inverse of :func:`encode_trajectory`: the stored arrays bit for bit.

    A version 2 or 3 message gives the full-rate fields at every sample, ``t = i *
    sample_dt``, and the muscle arrays at every ``meta["muscle_every"]``-th sample (see
    :func:`muscle_time`); a version 3 message written with ``muscle_series="viewing"`` holds no
    muscle arrays: they come back as NaN (:meth:`Run.trajectory` fills them from the run file's
    viewing channel). ``meta`` gains ``muscle_every``, ``muscle_series`` and
    ``muscle_precision``. A version 1 message (older files) gives every array at every sample.
    """
    header, start = _trajectory_header(data)
    version = header.get("version")
    if version not in (1, 2, 3):
        raise ValueError(f"unsupported trajectory message version {version}")
    if len(data) < start + header["body_nbytes"]:
        raise ValueError("trajectory message shorter than its header says")
    kwargs: dict[str, Any] = {}
    pending: dict[tuple[int, int], list[tuple[dict, np.ndarray]]] = {}
    later: list[tuple[dict, np.ndarray]] = []          # residuals of other arrays' predictions
    for col in header["columns"]:
        dtype, shape, filt = np.dtype(col["dtype"]), tuple(col["shape"]), col["filter"]
        if filt not in _FILTERS:
            raise ValueError(f"column {col['name']!r}: unknown filter {filt!r}")
        n = shape[0] if shape else 1
        k = int(np.prod(shape[1:], dtype=np.int64)) if len(shape) > 1 else 1
        lo = start + col["offset"]
        buf = data[lo:lo + col["nbytes"]]
        if len(buf) != n * k * dtype.itemsize or col["nbytes"] != len(buf):
            raise ValueError(f"column {col['name']!r}: {len(buf)} bytes for shape "
                             f"{list(shape)} of {dtype}")
        if filt == "raw":
            series = np.frombuffer(buf, dtype=dtype).reshape(k, n)
        else:
            series = _unplanes(buf, dtype, k, n)
        if filt == "delta5z-shuffle":
            pending.setdefault((n, _V1_DELTA_ORDER), []).append((col, series.view(np.int64)))
        elif filt == "delta-zigzag-shuffle":
            pending.setdefault((n, int(col["order"])), []).append((col, series.view(np.int64)))
        elif filt in ("kinematic-zigzag-shuffle", "integral-zigzag-shuffle",
                      "dynamic-zigzag-shuffle"):
            later.append((col, _unpredict(series.view(np.int64), int(col["order"]))))
        else:
            kwargs[col["name"]] = _unseries(series, shape, dtype)
    for (_, order), group in pending.items():
        x = _unpredict(np.concatenate([s for _, s in group]), order)
        row = 0
        for col, s in group:
            shape, dtype = tuple(col["shape"]), np.dtype(col["dtype"])
            kwargs[col["name"]] = _unseries(x[row:row + s.shape[0]].view(dtype), shape, dtype)
            row += s.shape[0]
    pred: dict[str, np.ndarray] = {}
    needs = {"kinematic-zigzag-shuffle": ("q", "qd"),
             "dynamic-zigzag-shuffle": ("q", "qd", "qdd")}
    while later:              # integrals in dependency order, then kinematics and dynamics
        waiting = {c["name"] for c, _ in later}
        for item in later:
            col, resid = item
            filt = col["filter"]
            if filt == "integral-zigzag-shuffle" and col["derivative"] in kwargs:
                f = kwargs[col["derivative"]]
                y = np.empty(tuple(col["shape"]), dtype=np.float64)
                _integrate(resid, _integral_steps(f, float(col["h"]), col["weights"]), y)
                kwargs[col["name"]] = y
                break
            if filt in needs and all(k in kwargs and k not in waiting for k in needs[filt]):
                name = col["predictor"]
                if name not in pred and version < 3:
                    hand, vel = _predict_hand(header["kinematics"], kwargs["q"], kwargs["qd"])
                    pred = {"hand": hand, "hand_vel": vel}
                elif name not in pred:      # all of them at once where possible
                    pred.update(_arm_predictions(header.get("kinematics"),
                                                 header.get("dynamics"), kwargs))
                if name not in pred:
                    raise ValueError(f"column {col['name']!r}: no {name} prediction (its "
                                     "header constants or input arrays are missing)")
                kwargs[col["name"]] = _from_ordered(_ordered(pred[name]).T + resid)
                break
        else:
            raise ValueError(f"column {later[0][0]['name']!r}: its prediction needs a column "
                             "the message does not hold")
        later.remove(item)
    if "crc32" in header:
        crc = 0
        for col in header["columns"]:
            a = np.ascontiguousarray(kwargs[col["name"]], dtype=np.dtype(col["dtype"]))
            crc = zlib.crc32(a.view(np.uint8).reshape(-1), crc)
        if crc != header["crc32"]:
            raise ValueError("the decoded arrays fail their CRC-32 (damaged message, or a "
                             "prediction computed differently on this machine)")
    for name, v in header["fields"].items():
        v = _unplain(v)
        kwargs[name] = tuple(v) if name in header["tuple_fields"] else v
    if version >= 2:
        n = int(header["n"])
        if header.get("time") == "implicit":
            kwargs["t"] = np.arange(n) * float(kwargs["sample_dt"])
        mode = header.get("muscles", "exact")
        meta = dict(kwargs.get("meta") or {})
        meta["muscle_every"] = int(header["muscle_every"])
        meta["muscle_series"] = mode
        if mode == "viewing":
            rows, nm = int(header["muscle_rows"]), len(kwargs.get("muscle_names") or ())
            for name in MUSCLE_FIELDS:
                kwargs[name] = np.full((rows, nm), np.nan)
            meta["muscle_precision"] = dict(header.get("muscle_precision") or {})
        else:
            meta["muscle_precision"] = {name: 0.0 for name in MUSCLE_FIELDS}
        kwargs["meta"] = meta
    known = {f.name for f in fields(Trajectory)}
    return Trajectory(**{k: v for k, v in kwargs.items() if k in known})


def _unseries(series: np.ndarray, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    if not shape:
        return np.array(series.reshape(()), dtype=dtype)
    out = np.ascontiguousarray(series.T).reshape(shape)
    return out.astype(out.dtype.newbyteorder("="), copy=False)


# ------------------------------------------------------------------ re-simulation
#: Largest difference [SI units] between a recording and its re-simulation that passes.
VERIFY_TOLERANCE = 1e-9


def simulation_settings(traj: Trajectory) -> dict:
    """The keywords of :func:`arm26.simulate` recorded in ``traj.meta`` (rtol, timestep,
    sample_dt, time_cap, settle_speed, settle_hold, start_window, muscle_forces)."""
    import inspect

    from arm26 import sim

    params = inspect.signature(sim.simulate).parameters
    return {k: v for k, v in (traj.meta or {}).items()
            if k in params and k not in ("model", "u", "duration")}


def resimulate(model: ArmModel, traj: Trajectory) -> Trajectory:
    """The episode of ``traj`` simulated again: same model, u, duration and settings."""
    from arm26 import sim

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
    prec = (stored.meta or {}).get("muscle_precision") or {}
    out: dict[str, tuple[float, float]] = {}
    for name in list(TIME_SERIES) + ["u"]:
        p = prec.get(name, 0.0) if name in MUSCLE_FIELDS else 0.0
        if p is None:
            continue                                # not recorded
        a = np.asarray(getattr(stored, name))
        b = np.asarray(getattr(fresh, name))
        if name in MUSCLE_FIELDS and a.shape[0] != b.shape[0]:
            b = b[::int((stored.meta or {}).get("muscle_every", 1))]
        if a.shape != b.shape:
            return math.inf, f"{name} (shape {a.shape} vs {b.shape})"
        if not a.size:
            out[name] = (0.0, float(p))
            continue
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        if p:
            same |= np.isnan(a)                     # a sample the viewing channel lacks
        d = np.where(same, 0.0, np.abs(a - b))
        out[name] = (float(np.max(np.where(np.isnan(d), np.inf, d))), float(p))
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


# =========================================================================== viewing channels
def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions (w, x, y, z)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _name(name: str) -> str:
    return json.dumps(name)


class _JsonRows:
    """A fixed JSON layout with numeric slots, rendered for many rows at once (compiled).

    ``parts`` is a list of literal JSON text and ``(column, decimals)`` slots. Slots constant
    over the rendered rows are written once into the row template; the others become
    fixed-width fields (:func:`_render_json`). All rows have the same length.
    """

    def __init__(self, parts: list[str | tuple[int, int]], ncols: int):
        self.parts = parts
        self.ncols = ncols
        dec = np.zeros(ncols, dtype=np.int64)
        lit, offs, cols, decs = [], [0], [], []
        text = ""
        for p in parts:
            if isinstance(p, tuple):
                dec[p[0]] = p[1]
                lit.append(text.encode())
                offs.append(offs[-1] + len(lit[-1]))
                cols.append(p[0])
                decs.append(p[1])
                text = ""
            else:
                text += p
        lit.append(text.encode())
        offs.append(offs[-1] + len(lit[-1]))
        self.decimals = dec
        self._lit = np.frombuffer(b"".join(lit), dtype=np.uint8)
        self._lit_off = np.array(offs, dtype=np.int64)
        self._cols = np.array(cols, dtype=np.int64)
        self._decs = np.array(decs, dtype=np.int64)
        self._scales = 10.0 ** self._decs
        self._lim = 9e15 / 10.0 ** dec

    def finite_rows(self, X: np.ndarray) -> np.ndarray:
        """Rows that can be rendered (finite, and small enough for int64 fixed point)."""
        return _rows_ok(np.ascontiguousarray(X, dtype=np.float64), self._lim)

    def render(self, X: np.ndarray) -> list[bytes]:
        """One JSON text per row of X (n, ncols); X must pass :meth:`finite_rows`."""
        out = self.render_matrix(X)
        buf, size = out.tobytes(), out.shape[1]
        return [buf[i * size:(i + 1) * size] for i in range(out.shape[0])]

    def render_matrix(self, X: np.ndarray, prefix: int = 0) -> np.ndarray:
        """As :meth:`render`, as one (n, prefix + L) uint8 array (all rows have the same
        length L), each row's text after ``prefix`` free bytes (room for an MCAP message
        record header)."""
        if X.shape[0] == 0:
            return np.zeros((0, prefix), dtype=np.uint8)
        V, const, pos, width, template = _json_layout(
            np.ascontiguousarray(X, dtype=np.float64), self._cols, self._scales, self._decs,
            self._lit, self._lit_off)
        out = np.empty((X.shape[0], prefix + template.size), dtype=np.uint8)
        _json_fill(out[:, prefix:], template, V, const, pos, width, self._decs)
        return out


# Decimals of the viewing channels (SI units): resolution well below what a plot or the 3D
# view shows (q 1e-4 rad = 0.006 deg, the hand to 0.1 mm, its speed to 1e-5 m/s: the rest
# threshold is 1e-4 m/s). Every decimal costs 1-3 kB per 4.5 s episode after compression.
# The muscle values double as the muscle arrays of a "viewing" run file (VIEW_PRECISION).
_DEC = {"episode": 0, "t": 3, "q": 4, "qd": 2, "tau": 2, "pos": 4, "speed": 5,
        "u": 6, "gamma": 5, "act": 5, "l_ce": 5, "f_mtu": 1, "sec": 0, "nsec": 0, "trans": 5,
        "rot": 4}
#: The muscle arrays of ``/arm26/state`` (what ``run.trajectory(i)`` of a file written with
#: ``muscle_series="viewing"`` gives): the largest rounding error of each [SI units], half a
#: unit of its last decimal; None: not in the viewing channel (NaN in the trajectory).
VIEW_PRECISION: dict[str, float | None] = {
    f: (0.5 * 10.0 ** -_DEC[f] if f in _DEC else None) for f in MUSCLE_FIELDS}
#: /tf holds every this many-th viewing sample (and the last): 50 Hz; Foxglove's 3D panel
#: interpolates between transforms.
TF_EVERY = 2


class _Viewer:
    """Builds the viewing messages of one model: /arm26/state, /tf and /arm26/scene."""

    def __init__(self, model: ArmModel):
        import mujoco

        m = model.mj_model
        self.model = model
        nj, nm = len(model.joint_names), len(model.muscle_names)
        # ---- /arm26/state: columns and layout
        parts: list[str | tuple[int, int]] = []
        col = 0

        def slot(dec: int) -> tuple[int, int]:
            nonlocal col
            col += 1
            return (col - 1, dec)

        def obj(key: str, names, dec: int, first: bool = False) -> None:
            parts.append(("" if first else ",") + f'"{key}":{{')
            for i, nme in enumerate(names):
                parts.append(("," if i else "") + f"{_name(nme)}:")
                parts.append(slot(dec))
            parts.append("}")

        parts.append('{"episode":')
        parts.append(slot(_DEC["episode"]))
        parts.append(',"t":')
        parts.append(slot(_DEC["t"]))
        for key in ("q", "qd", "tau"):
            obj(key, model.joint_names, _DEC[key])
        parts.append(',"hand":{')
        for i, (key, dec) in enumerate((("x", "pos"), ("z", "pos"), ("speed", "speed"))):
            parts.append(("," if i else "") + f'"{key}":')
            parts.append(slot(_DEC[dec]))
        parts.append("}")
        for key in ("u", "gamma", "act", "l_ce", "f_mtu"):
            obj(key, model.muscle_names, _DEC[key])
        parts.append("}")
        self.state_layout = _JsonRows(parts, col)
        assert col == 2 + 3 * nj + 3 + 5 * nm

        # ---- /tf: frames for the 3D panel. Each moving body's frame, relative to its parent,
        # is named after its joint (shoulder, elbow), a fixed body after the body, the hand
        # site "hand"; the root is "world".
        def body_frame(b: int) -> str:
            if b == 0:
                return "world"
            for j in range(m.njnt):
                if m.jnt_bodyid[j] == b:
                    return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
            return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}"

        self.body_frame = body_frame
        self.frames: list[tuple[str, str, int]] = []       # (parent, child, joint or -1)
        self._statics: list[tuple[np.ndarray, np.ndarray]] = []
        for b in range(1, m.nbody):
            joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] == b]
            self.frames.append((body_frame(int(m.body_parentid[b])), body_frame(b),
                                joints[0] if joints else -1))
            self._statics.append((m.body_pos[b].copy(), m.body_quat[b].copy()))
        sid = model.hand_site_id
        self.frames.append((body_frame(int(m.site_bodyid[sid])), "hand", -1))
        self._statics.append((m.site_pos[sid].copy(), m.site_quat[sid].copy()))
        # per joint: anchor and axis in its body's frame, reference angle (Trajectory.q columns
        # follow MuJoCo's joint order)
        self._jnt = [(m.jnt_pos[j].copy(), m.jnt_axis[j].copy(),
                      float(m.qpos0[m.jnt_qposadr[j]])) for j in range(m.njnt)]
        # the same per frame as arrays for _tf_matrix: joint (-1 fixed), pos, quat, joint
        # anchor, axis, reference angle
        jnt = [self._jnt[j] if j >= 0 else (np.zeros(3), np.zeros(3), 0.0)
               for _, _, j in self.frames]
        self._frame_table = (
            np.array([j for _, _, j in self.frames], dtype=np.int64),
            np.array([p for p, _ in self._statics], dtype=np.float64),
            np.array([q for _, q in self._statics], dtype=np.float64),
            np.array([a for a, _, _ in jnt], dtype=np.float64),
            np.array([x for _, x, _ in jnt], dtype=np.float64),
            np.array([r for _, _, r in jnt], dtype=np.float64))
        parts = ['{"transforms":[']
        for i, (parent, child, _) in enumerate(self.frames):
            parts += [("," if i else "") + '{"timestamp":{"sec":', (0, _DEC["sec"]),
                      ',"nsec":', (1, _DEC["nsec"]),
                      f'}},"parent_frame_id":{_name(parent)},"child_frame_id":{_name(child)},'
                      '"translation":{"x":']
            base = 2 + 7 * i
            for k, key in enumerate(("x", "y", "z")):
                parts += ([f',"{key}":'] if k else []) + [(base + k, _DEC["trans"])]
            parts.append('},"rotation":{"x":')
            for k, key in enumerate(("x", "y", "z", "w")):
                parts += ([f',"{key}":'] if k else []) + [(base + 3 + k, _DEC["rot"])]
            parts.append("}}")
        parts.append("]}")
        self.tf_layout = _JsonRows(parts, 2 + 7 * len(self.frames))
        self._scene_entities = self._scene(m, mujoco)
        self._scene_parts: list[bytes] | None = None
        self._nj, self._nm = nj, nm

    # ----------------------------------------------------------------- transforms
    def frame_poses(self, q: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per frame, translation (n, 3) and rotation quaternion (n, 4; w, x, y, z) relative
        to its parent, for joint angles ``q`` (n, n_joints)."""
        n = q.shape[0]
        out = []
        for (_, _, j), (pos, quat) in zip(self.frames, self._statics, strict=True):
            if j < 0:
                out.append((np.broadcast_to(pos, (n, 3)), np.broadcast_to(quat, (n, 4))))
                continue
            jpos, axis, ref = self._jnt[j]
            half = 0.5 * (q[:, j] - ref)
            rq = np.empty((n, 4))
            rq[:, 0] = np.cos(half)
            rq[:, 1:] = np.sin(half)[:, None] * axis
            w, x, y, z = quat
            left = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
            rot = rq @ left.T                      # quat * rq
            if not jpos.any():
                trans = np.broadcast_to(pos, (n, 3))
            else:  # the body turns about the joint anchor: p = pos + quat (jpos - R jpos)
                shift = jpos - _quat_rotate(rq, np.broadcast_to(jpos, (n, 3)))
                trans = pos + _quat_rotate(np.broadcast_to(quat, (n, 4)), shift)
            out.append((trans, rot))
        return out

    # ----------------------------------------------------------------- scene
    def _scene(self, m, mujoco) -> list[dict]:
        """The model's visible geoms (group < 3) and the hand site as SceneEntity dicts."""
        by_frame: dict[str, dict[str, list]] = {}

        def prim(pos, quat, size, rgba) -> dict:
            return {"pose": {"position": dict(zip("xyz", map(float, pos), strict=True)),
                             "orientation": {"x": float(quat[1]), "y": float(quat[2]),
                                             "z": float(quat[3]), "w": float(quat[0])}},
                    "size": dict(zip("xyz", map(float, size), strict=True)),
                    "color": dict(zip("rgba", map(float, rgba), strict=True))}

        def entity(frame: str) -> dict[str, list]:
            return by_frame.setdefault(frame, {"cubes": [], "spheres": [], "cylinders": []})

        for g in range(m.ngeom):
            if m.geom_group[g] >= 3 or m.geom_rgba[g, 3] <= 0:
                continue
            ent = entity(self.body_frame(int(m.geom_bodyid[g])))
            pos, quat, size, rgba = m.geom_pos[g], m.geom_quat[g], m.geom_size[g], m.geom_rgba[g]
            t = int(m.geom_type[g])     # a numpy int is not `in` a tuple of mjtGeom members
            if t == mujoco.mjtGeom.mjGEOM_BOX:
                ent["cubes"].append(prim(pos, quat, 2 * size, rgba))
            elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
                ent["spheres"].append(prim(pos, quat, [2 * size[0]] * 3, rgba))
            elif t in (mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_CAPSULE):
                r, h = size[0], size[1]
                ent["cylinders"].append(prim(pos, quat, [2 * r, 2 * r, 2 * h], rgba))
                if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
                    for s in (-1.0, 1.0):
                        end = pos + _quat_rotate(quat, np.array([0.0, 0.0, s * h]))
                        ent["spheres"].append(prim(end, quat, [2 * r] * 3, rgba))
        sid = self.model.hand_site_id
        entity("hand")["spheres"].append(prim([0, 0, 0], [1, 0, 0, 0],
                                              [2 * m.site_size[sid, 0]] * 3, m.site_rgba[sid]))
        return [{"frame_id": f, "id": f"arm26/{f}", "frame_locked": True,
                 "lifetime": {"sec": 0, "nsec": 0}, **{k: v for k, v in e.items() if v}}
                for f, e in by_frame.items()]

    def scene(self, t0_ns: int) -> bytes:
        """foxglove.SceneUpdate replacing the scene at the start of an episode."""
        if self._scene_parts is None:          # the JSON once; only the stamps change
            msg = {"deletions": [{"timestamp": "@stamp@", "type": 1, "id": ""}],
                   "entities": [{"timestamp": "@stamp@", **e} for e in self._scene_entities]}
            self._scene_parts = [p.encode() for p in _dumps(msg).split('"@stamp@"')]
        stamp = b'{"sec":%d,"nsec":%d}' % divmod(int(t0_ns), 1_000_000_000)
        return stamp.join(self._scene_parts)

    # ----------------------------------------------------------------- per-step messages
    @staticmethod
    def sample_indices(traj: Trajectory) -> np.ndarray:
        """Indices of the samples shown at :data:`VIEW_RATE` (always including the last)."""
        n = traj.n
        step = max(1, int(round(1.0 / (VIEW_RATE * traj.sample_dt)))) if traj.sample_dt else 1
        idx = np.arange(0, n, step)
        if n and idx[-1] != n - 1:
            idx = np.append(idx, n - 1)
        return idx

    @staticmethod
    def tf_rows(n: int) -> np.ndarray:
        """Which of n viewing rows /tf shows: every :data:`TF_EVERY`-th and the last."""
        rows = np.arange(0, n, TF_EVERY)
        if n and rows[-1] != n - 1:
            rows = np.append(rows, n - 1)
        return rows

    def messages(self, traj: Trajectory, episode: int, t0_ns: int, prefix: int = 0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Log times [ns] and JSON texts, as (n, prefix + L) uint8 arrays (the text after
        ``prefix`` free bytes), of one episode's /arm26/state (100 Hz) and /tf (50 Hz):
        ``(times, state, tf_times, tf)``.

        Samples with a non-finite value (a failed episode's last rows) are left out.
        """
        idx = self.sample_indices(traj)
        times = t0_ns + np.round(traj.t[idx] * 1e9).astype(np.int64)
        state = self.state_rows(traj, idx, episode)
        ok = self.state_layout.finite_rows(state)
        if not ok.all():
            idx, times, state = idx[ok], times[ok], state[ok]
        rows = self.tf_rows(idx.size)
        tf_times = times[rows]
        tf = np.empty((rows.size, self.tf_layout.ncols))
        _tf_matrix(tf, np.ascontiguousarray(traj.q[idx[rows]], dtype=np.float64), tf_times,
                   *self._frame_table)
        good = self.tf_layout.finite_rows(tf)
        if not good.all():
            tf_times, tf = tf_times[good], tf[good]
        return (times, self.state_layout.render_matrix(state, prefix), tf_times,
                self.tf_layout.render_matrix(tf, prefix))

    def state_rows(self, traj: Trajectory, idx: np.ndarray, episode: int) -> np.ndarray:
        """The numbers of /arm26/state at the samples idx, (n, columns) in layout order:
        episode, t, q, qd, tau, hand, hand speed, u, gamma, act, l_ce, f_mtu (compiled:
        :func:`_state_matrix`)."""
        X = np.empty((idx.size, self.state_layout.ncols))
        arrays = tuple(np.ascontiguousarray(getattr(traj, name), dtype=np.float64) for name in
                       ("q", "qd", "tau", "hand", "hand_vel", "gamma", "act", "l_ce", "f_mtu"))
        _state_matrix(X, np.ascontiguousarray(idx, dtype=np.int64), float(episode),
                      np.ascontiguousarray(traj.t, dtype=np.float64), arrays,
                      np.ascontiguousarray(traj.u, dtype=np.float64))
        return X


# =========================================================================== environment
def _git_commit() -> dict[str, str]:
    """Commit and dirty flag of the checkout holding this package, if it is one."""
    root = Path(__file__).resolve().parents[1]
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
    import mcap
    import mujoco
    import scipy

    from arm26 import __version__

    def ver(mod) -> str:
        return str(getattr(mod, "__version__", "unknown"))

    from importlib.metadata import PackageNotFoundError, version
    try:
        mcap_version = version("mcap")
    except PackageNotFoundError:  # pragma: no cover
        mcap_version = ver(mcap)
    env = {"arm26_version": __version__, "mujoco_version": mujoco.__version__,
           "numpy_version": np.__version__, "scipy_version": ver(scipy),
           "mcap_version": mcap_version, "python_version": platform.python_version(),
           "platform": platform.platform(),
           "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    env.update(_git_commit())
    return env


# =========================================================================== MCAP writing
_MSG_HEAD = np.dtype([("op", "u1"), ("len", "<u8"), ("ch", "<u2"), ("seq", "<u4"),
                      ("log", "<u8"), ("pub", "<u8")])          # packed: 31 bytes


@dataclass
class _Prefixed:
    """One message in ``buf[31:]``; ``buf[:31]`` is free for its record header."""
    buf: np.ndarray


@dataclass
class _PrefixedRows:
    """Equally long messages, one per row of ``rows[:, 31:]``; ``rows[:, :31]`` is free for
    their record headers."""
    rows: np.ndarray


@dataclass
class _Prepared:
    parts: list            # the uncompressed records, in order (bytes-like)
    size: int
    index: dict[int, list[tuple[np.ndarray, np.ndarray]]]
    lo: int
    hi: int


class _McapFile:
    """Writes an MCAP file record by record (mcap.dev/spec), one chunk per call of
    :meth:`chunk`.

    The records come from ``mcap.records``; message records, message indexes and chunks are
    assembled here with numpy, because the viewing channels of one episode are hundreds of
    equally long messages (mcap's ``Writer`` would add them one Python call at a time). Schemas
    and channels are written outside chunks, so every chunk is self-contained; the summary
    section (repeated schemas and channels, statistics, chunk/attachment/metadata indexes,
    summary offsets) and the footer are written by :meth:`finish`, like ``mcap.writer.Writer``
    does. Files are read back by ``mcap.reader`` in the tests.
    """

    def __init__(self, f, library: str, zstd_level: int):
        self.f = f
        self.pos = 0
        self._zstd = zstandard.ZstdCompressor(level=zstd_level, write_checksum=True)
        self._zstd_traj = zstandard.ZstdCompressor(level=ZSTD_LEVEL_TRAJECTORY,
                                                   write_checksum=True)
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.chunk_indexes: list[ChunkIndex] = []
        self.attachment_indexes: list[AttachmentIndex] = []
        self.metadata_indexes: list[MetadataIndex] = []
        self.counts: dict[int, int] = {}
        self.t_range: tuple[int, int] | None = None
        self._write(_MCAP_MAGIC)
        self._record(Header(profile="", library=library))

    def _write(self, data: bytes) -> None:
        self.f.write(data)
        self.pos += len(data)

    def _record(self, rec) -> tuple[int, int]:
        rb = RecordBuilder()
        rec.write(rb)
        data = rb.end()
        start = self.pos
        self._write(data)
        return start, len(data)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        start, length = self._record(Metadata(name=name, metadata=data))
        self.metadata_indexes.append(MetadataIndex(offset=start, length=length, name=name))

    def attachment(self, name: str, media_type: str, data: bytes) -> None:
        now = time.time_ns()
        start, length = self._record(Attachment(create_time=now, log_time=0, name=name,
                                                media_type=media_type, data=data))
        self.attachment_indexes.append(AttachmentIndex(
            offset=start, length=length, log_time=0, create_time=now, data_size=len(data),
            name=name, media_type=media_type))

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        s = Schema(id=len(self.schemas) + 1, name=name, encoding=encoding, data=data)
        self.schemas.append(s)
        self._record(s)
        return s.id

    def channel(self, topic: str, encoding: str, schema_id: int,
                metadata: dict[str, str] | None = None) -> int:
        c = Channel(id=len(self.channels) + 1, topic=topic, message_encoding=encoding,
                    schema_id=schema_id, metadata=dict(metadata or {}))
        self.channels.append(c)
        self._record(c)
        return c.id

    def chunk(self, groups: list[tuple[int, np.ndarray, int, Any]],
              trajectory: bool = False) -> None:
        """Write one chunk holding, per group ``(channel, log_times, sequence, payloads)``,
        one message per log time, followed by its message indexes. ``payloads`` is a list of
        bytes, an (n, L) uint8 array of equally long messages, or a :class:`_Prefixed` buffer
        (one message)."""
        prepared = self.prepare(groups)
        if prepared is not None:
            self.emit(prepared, self.compress(prepared, trajectory))

    def prepare(self, groups: list[tuple[int, np.ndarray, int, Any]]) -> _Prepared | None:
        """The uncompressed records of a chunk and their index (see :meth:`chunk`)."""
        parts: list = []
        index: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        at = 0
        lo, hi = None, None
        for ch, times, seq, payload in groups:
            times = np.asarray(times, dtype=np.uint64)
            n = times.size
            if n == 0:
                continue
            if isinstance(payload, _Prefixed):
                t = int(times[0])
                payload.buf[:31] = np.frombuffer(struct.pack(
                    "<BQHIQQ", _OP_MESSAGE, payload.buf.size - 9, ch, seq, t, t), np.uint8)
                parts.append(payload.buf)
                offsets = np.array([at], dtype=np.uint64)
                at += payload.buf.size
            elif isinstance(payload, _PrefixedRows | np.ndarray):
                if isinstance(payload, _PrefixedRows):
                    rows = payload.rows
                else:
                    rows = np.empty((n, 31 + payload.shape[1]), dtype=np.uint8)
                    rows[:, 31:] = payload
                size = rows.shape[1]
                head = np.frombuffer(struct.pack("<BQHI", _OP_MESSAGE, size - 9, ch, seq),
                                     np.uint8)
                rows[:, :15] = head
                stamp = times.astype("<u8").view(np.uint8).reshape(n, 8)
                rows[:, 15:23] = stamp
                rows[:, 23:31] = stamp
                parts.append(rows)
                offsets = at + np.arange(n, dtype=np.uint64) * np.uint64(size)
                at += n * size
            else:
                offs = []
                for t, d in zip(times.tolist(), payload, strict=True):
                    parts.append(struct.pack("<BQHIQQ", _OP_MESSAGE, 22 + len(d), ch, seq, t,
                                             t))
                    parts.append(d)
                    offs.append(at)
                    at += 31 + len(d)
                offsets = np.array(offs, dtype=np.uint64)
            index.setdefault(ch, []).append((times, offsets))
            t0, t1 = int(times.min()), int(times.max())
            lo = t0 if lo is None else min(lo, t0)
            hi = t1 if hi is None else max(hi, t1)
        if lo is None:
            return None
        return _Prepared(parts, at, index, lo, hi)

    def compress(self, prepared: _Prepared, trajectory: bool = False) -> tuple[bytes, int]:
        """(zstd data, CRC-32 of the records: 0, none; the zstd frame carries the checksum
        of its content, which every zstd decoder verifies, at a fraction of the cost)."""
        z = self._zstd_traj if trajectory else self._zstd
        parts = prepared.parts
        if len(parts) == 1:
            return z.compress(parts[0]), 0
        c = z.compressobj(size=prepared.size)
        out = [c.compress(p) for p in parts]
        out.append(c.flush())
        return b"".join(out), 0

    def emit(self, prepared: _Prepared, compressed: tuple[bytes, int]) -> None:
        """Write a prepared chunk and its message indexes."""
        data, crc = compressed
        lo, hi, size = prepared.lo, prepared.hi, prepared.size
        start = self.pos
        body = 8 + 8 + 8 + 4 + 4 + 4 + 8 + len(data)
        self._write(struct.pack("<BQQQQII4sQ", _OP_CHUNK, body, lo, hi, size, crc, 4, b"zstd",
                                len(data)))
        self._write(data)
        mi_start = self.pos
        mi_offsets = {}
        parts = []
        at = self.pos
        for ch, lst in prepared.index.items():
            times, offs = lst[0] if len(lst) == 1 else (np.concatenate([t for t, _ in lst]),
                                                         np.concatenate([o for _, o in lst]))
            entries = np.empty((times.size, 2), dtype="<u8")
            if times.size > 1 and not (times[1:] >= times[:-1]).all():
                order = np.argsort(times, kind="stable")
                times, offs = times[order], offs[order]
            entries[:, 0], entries[:, 1] = times, offs
            mi_offsets[ch] = at
            parts.append(struct.pack("<BQHI", _OP_MESSAGE_INDEX, 6 + 16 * times.size, ch,
                                     16 * times.size))
            parts.append(entries.tobytes())
            at += 15 + 16 * times.size
            self.counts[ch] = self.counts.get(ch, 0) + times.size
        self._write(b"".join(parts))
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=lo, message_end_time=hi, chunk_start_offset=start,
            chunk_length=9 + body, message_index_offsets=mi_offsets,
            message_index_length=self.pos - mi_start, compression="zstd",
            compressed_size=len(data), uncompressed_size=size))
        self.t_range = (lo, hi) if self.t_range is None else (min(self.t_range[0], lo),
                                                              max(self.t_range[1], hi))

    def finish(self) -> None:
        """Data end, summary section, summary offsets, footer, closing magic."""
        self._record(DataEnd(data_section_crc=0))
        summary_start = self.pos
        rb = RecordBuilder()
        offsets = []

        def group(opcode: int, records) -> None:
            begin = rb.count
            for r in records:
                r.write(rb)
            if rb.count > begin:
                offsets.append(SummaryOffset(group_opcode=opcode,
                                             group_start=summary_start + begin,
                                             group_length=rb.count - begin))

        lo, hi = self.t_range or (0, 0)
        stats = Statistics(message_count=sum(self.counts.values()),
                           schema_count=len(self.schemas), channel_count=len(self.channels),
                           attachment_count=len(self.attachment_indexes),
                           metadata_count=len(self.metadata_indexes),
                           chunk_count=len(self.chunk_indexes), message_start_time=lo,
                           message_end_time=hi, channel_message_counts=dict(self.counts))
        group(Opcode.SCHEMA, self.schemas)
        group(Opcode.CHANNEL, self.channels)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self.chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self.attachment_indexes)
        group(Opcode.METADATA_INDEX, self.metadata_indexes)
        summary_offset_start = summary_start + rb.count
        for o in offsets:
            o.write(rb)
        summary = rb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start,
                                     summary_offset_start), crc)
        self._write(summary)
        self._record(Footer(summary_start=summary_start,
                            summary_offset_start=summary_offset_start, summary_crc=crc))
        self._write(_MCAP_MAGIC)


# =========================================================================== writer
#: fdatasync where the OS has it (data and size on disk; the rest of the inode may lag).
_fdatasync = getattr(os, "fdatasync", os.fsync)
_monotonic = time.monotonic


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path.parent, os.O_RDONLY)
    except OSError:  # pragma: no cover  (platforms without directory fds)
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


class RunWriter:
    """Writes one optimisation run to an MCAP file (see the module docstring).

    Use as a context manager::

        with RunWriter("recordings/run.mcap", config, model) as rec:
            for k in range(budget):
                ...
                rec.write_episode(k, traj, {"u": list(u), "J_total": J, "costs": {...}})

    Args:
        path: the file to create.
        config: the run configuration (JSON-able: cost, task, optimiser and settings, seed,
            budget, ...); stored as given and returned by ``read_run(path).config``.
        model: the ArmModel simulated; its exact MJCF is embedded.
        overwrite: replace an existing file (default: refuse, FileExistsError).
        fsync: ``fdatasync`` the file in the background (power-loss safety; on by default);
            a kill of the process needs no sync: every episode is flushed to the OS anyway.
        sync_interval: with ``fsync``, sync after an episode when the last sync is at least
            this many seconds old (default :data:`SYNC_INTERVAL`; 0: after every episode), and
            at close. A power loss then costs at most the episodes of the last interval.
        muscle_series: ``"viewing"`` (default): the per-muscle arrays are kept once, as the
            100 Hz viewing channel ``/arm26/state`` shows them (``run.trajectory(i)`` gives
            them at :data:`VIEW_PRECISION`; ``full=True`` re-simulates them exactly);
            ``"exact"``: also stored exactly (float64 at 100 Hz) in the trajectory message,
            ~40 % more bytes per episode.

    The file is created atomically (written as ``<path>.tmp`` and renamed once its header,
    metadata and model are on disk), so ``path`` never holds a file without its configuration.
    """

    def __init__(self, path: str | Path, config: Mapping[str, Any], model: ArmModel, *,
                 overwrite: bool = False, fsync: bool = True, muscle_series: str = "viewing",
                 sync_interval: float = SYNC_INTERVAL):
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it or use "
                                  "RunWriter.resume(path) to continue it")
        if not isinstance(config, Mapping):
            raise TypeError(f"config must be a mapping, got {type(config).__name__}")
        try:
            config_json = _dumps(dict(config))
        except TypeError as exc:
            raise TypeError(f"config is not JSON-serialisable: {exc}") from None
        self._init_state(path, json.loads(config_json), model, fsync, muscle_series,
                         sync_interval)
        self._open(environment(), resumes=[])
        self._commit()

    # ----------------------------------------------------------------- construction
    def _init_state(self, path: Path, config: dict, model: ArmModel, fsync: bool,
                    muscle_series: str, sync_interval: float = SYNC_INTERVAL) -> None:
        sync_interval = float(sync_interval)
        if not sync_interval >= 0:
            raise ValueError(f"sync_interval must be >= 0 seconds, got {sync_interval!r}")
        if muscle_series not in MUSCLE_SERIES:
            raise ValueError(f"muscle_series must be one of {MUSCLE_SERIES}, got "
                             f"{muscle_series!r}")
        self.muscle_series = muscle_series
        self.path = path
        self.config = config
        self.model = model
        self.episodes: list[dict] = []
        self._fsync = fsync
        self.sync_interval = sync_interval
        self._last_sync = -math.inf
        # a worker thread runs the fdatasyncs while the next episodes are simulated
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="arm26-recording")
        self._pending_sync: Future | None = None
        self._t_next_ns = 0
        self._best = (math.inf, -1)
        self._closed = False
        self._viewer = _Viewer(model)
        self._kin = _kinematics(model)
        self._dyn = _dynamics(model)
        self._choices: dict[str, Choice] | None = None     # the codec's predictors (tuned)
        self._tuned_at = 0

    def _open(self, env: dict[str, str], resumes: list[dict]) -> None:
        """Start a fresh MCAP file at ``<path>.tmp`` with metadata, model and channels."""
        from arm26 import __version__

        self._tmp = self.path.with_name(self.path.name + ".tmp")
        self._file = open(self._tmp, "wb")  # noqa: SIM115 (kept open for the run)
        w = _McapFile(self._file, f"arm26/{__version__}", ZSTD_LEVEL)
        self._mcap = w
        model = self.model
        w.metadata("arm26.config", {"format": FORMAT, "config": _dumps(self.config),
                                    **{str(k): v if isinstance(v, str) else _dumps(v)
                                       for k, v in self.config.items()
                                       if str(k) not in ("format", "config")}})
        w.metadata("arm26.environment", dict(env))
        model_meta = {"sha256": model.sha256, "attachment": MODEL_ATTACHMENT,
                      "muscle_names": _dumps(list(model.muscle_names)),
                      "joint_names": _dumps(list(model.joint_names)),
                      "timestep": repr(model.timestep)}
        w.metadata("arm26.model", model_meta)
        w.metadata("arm26.recording", {"muscle_series": self.muscle_series,
                                       "trajectory_version": str(TRAJECTORY_VERSION),
                                       "view_rate": repr(VIEW_RATE), "tf_every": str(TF_EVERY)})
        for r in resumes:
            w.metadata("arm26.resume", r)
        w.attachment(MODEL_ATTACHMENT, "application/xml", model.xml.encode())
        js = schemas.schema_bytes
        defs = [
            (TOPIC_RUN, schemas.RUN_SCHEMA),
            (TOPIC_EPISODE, schemas.SUMMARY_SCHEMA),
            (TOPIC_SCENE, schemas.SCENE_UPDATE_SCHEMA),
            (TOPIC_STATE, schemas.state_schema(model.joint_names, model.muscle_names)),
            (TOPIC_TF, schemas.FRAME_TRANSFORMS_SCHEMA),
        ]
        self._chan: dict[str, int] = {}
        for topic, schema in defs:
            sid = w.schema(schema["title"], "jsonschema", js(schema))
            self._chan[topic] = w.channel(topic, "json", sid)
        sid = w.schema("arm26.TrajectoryColumns", TRAJECTORY_ENCODING,
                       js(schemas.TRAJECTORY_HEADER_SCHEMA))
        self._chan[TOPIC_TRAJECTORY] = w.channel(
            TOPIC_TRAJECTORY, TRAJECTORY_ENCODING, sid,
            {"layout": "magic ARM26TRJ, uint32 LE header length, JSON header, pad to 8, "
                       "columns (see docs/recording.md)"})
        run_msg = {"format": FORMAT, "config": self.config, "environment": env,
                   "model": {**model_meta, "muscle_names": list(model.muscle_names),
                             "joint_names": list(model.joint_names)}}
        w.chunk([(self._chan[TOPIC_RUN], np.zeros(1, np.int64), 0, [_dumps(run_msg).encode()])])
        self._sync()

    def _commit(self) -> None:
        """Atomically move the fresh file to its final name (the handle stays valid)."""
        self._sync(force=True)
        os.replace(self._tmp, self.path)
        _fsync_dir(self.path)

    def _sync(self, force: bool = False) -> None:
        self._wait_sync()
        self._file.flush()
        if self._fsync or force:
            _fdatasync(self._file.fileno())

    def _wait_sync(self) -> None:
        if self._pending_sync is not None:
            self._pending_sync.result()
            self._pending_sync = None

    # ----------------------------------------------------------------- episodes
    @property
    def n_episodes(self) -> int:
        """Number of episodes in the file so far."""
        return len(self.episodes)

    def _complete_summary(self, index: int, traj: Trajectory, summary: Mapping) -> dict:
        s = dict(summary)
        if "J_total" not in s:
            raise ValueError("summary must hold 'J_total'")
        s["index"] = index
        s.setdefault("u", [float(x) for x in traj.u])
        s.setdefault("status", traj.status)
        if "settle_time" not in s and traj.settle_time is not None:
            s["settle_time"] = float(traj.settle_time)
        if s.get("settle_time", 0) is None:
            del s["settle_time"]
        if "endpoint" not in s and traj.n:
            s["endpoint"] = [float(x) for x in traj.endpoint]
        J = float(s["J_total"])
        best, best_i = self._best
        is_best = J < best  # NaN never becomes the best
        if is_best:
            best, best_i = J, index
        s.setdefault("best_so_far", best if best_i >= 0 else J)
        s.setdefault("best_index", best_i if best_i >= 0 else index)
        s.setdefault("is_best", bool(is_best))
        self._best = (best, best_i)
        s["t_start_ns"] = self._t_next_ns
        s["t_start"] = self._t_next_ns / 1e9
        s["duration"] = float(traj.t[-1]) if traj.n else 0.0
        s["n_samples"] = traj.n
        return s

    def write_episode(self, index: int, traj: Trajectory, summary: Mapping[str, Any]) -> dict:
        """Append one episode; returns the summary as recorded.

        Args:
            index: the episode number; must be the next one (``n_episodes``).
            traj: the simulated Trajectory (stored losslessly).
            summary: floats/lists/strings: ``J_total`` (required), ``u`` (the optimiser's x,
                exactly; default ``traj.u``), ``costs`` (every cost term by name), and any
                other fields. ``status``, ``settle_time`` and ``endpoint`` default to the
                trajectory's; ``best_so_far``, ``best_index``, ``is_best`` are filled in unless
                given; ``t_start``, ``t_start_ns``, ``duration``, ``n_samples`` are set here.

        On return the episode is in the operating system's hands (flushed: it survives a kill
        of the process); it reaches the disk by the background sync (``sync_interval``).
        """
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        if index != len(self.episodes):
            raise ValueError(f"episode index {index} out of order: expected "
                             f"{len(self.episodes)}")
        if tuple(traj.muscle_names) != tuple(self.model.muscle_names):
            raise ValueError(f"trajectory muscles {traj.muscle_names} do not match the model's "
                             f"{self.model.muscle_names}")
        best_before = self._best
        try:
            s = self._complete_summary(index, traj, summary)
            summary_bytes = _dumps(s).encode()
        except (TypeError, ValueError):
            self._best = best_before
            raise
        t0 = self._t_next_ns
        ch, w = self._chan, self._mcap
        t0s = np.array([t0], dtype=np.int64)
        if self._tunes_on(index, traj.n):
            self._choices, self._tuned_at = self._tune(traj), index
        traj_chunk = w.prepare([(ch[TOPIC_TRAJECTORY], t0s, index, _Prefixed(
            _encode_trajectory_buffer(traj, index, 31, self._kin, self._choices or {},
                                      dyn=self._dyn, muscles=self.muscle_series,
                                      precision=VIEW_PRECISION)))])
        times, state, tf_times, tf = self._viewer.messages(traj, index, t0, prefix=31)
        view_chunk = w.prepare([(ch[TOPIC_SCENE], t0s, index, [self._viewer.scene(t0)]),
                                (ch[TOPIC_STATE], times, index, _PrefixedRows(state)),
                                (ch[TOPIC_TF], tf_times, index, _PrefixedRows(tf))])
        self._wait_sync()
        # chunk 1: the lossless trajectory; chunk 2: the viewing channels, topic by topic
        # (compresses better than interleaved in time); chunk 3: the summary, last: the
        # episode counts as recorded once its summary is in the file
        w.emit(traj_chunk, w.compress(traj_chunk, trajectory=True))
        w.emit(view_chunk, w.compress(view_chunk))
        w.chunk([(ch[TOPIC_EPISODE], t0s, index, [summary_bytes])])
        self._file.flush()            # in the OS now: survives a SIGKILL of this process
        if self._fsync:               # on the disk (power loss) once the worker has synced
            now = _monotonic()
            if now - self._last_sync >= self.sync_interval:
                self._last_sync = now
                self._pending_sync = self._pool.submit(_fdatasync, self._file.fileno())
        self.episodes.append(_unplain(json.loads(summary_bytes)))
        self._t_next_ns = t0 + int(round(s["duration"] * 1e9)) + _GAP_NS
        return self.episodes[-1]

    def _tune(self, traj: Trajectory) -> dict[str, Choice]:
        return tune_codec(traj, _KINEMATIC, self._dyn, self.muscle_series)

    def _tunes_on(self, index: int, n: int) -> bool:
        """Whether the codec is tuned on episode ``index`` of ``n`` samples (a function of the
        episode sequence only, so a resumed run encodes like an uninterrupted one)."""
        return n >= _TUNE_MIN_ROWS and (self._choices is None
                                        or index - self._tuned_at >= RETUNE_EVERY)

    # ----------------------------------------------------------------- closing
    def close(self, status: str = "finished") -> None:
        """Write the MCAP summary section and footer and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._wait_sync()
            self._mcap.metadata("arm26.end", {"status": status,
                                              "n_episodes": str(len(self.episodes))})
            self._mcap.finish()
            self._sync(force=True)
        finally:
            self._pool.shutdown(wait=True)
            self._file.close()

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif issubclass(exc_type, KeyboardInterrupt | SystemExit):
            self.close(status=f"interrupted: {exc_type.__name__}")
        else:
            self.close(status=f"aborted: {exc_type.__name__}: {exc}")

    # ----------------------------------------------------------------- resume
    @classmethod
    def resume(cls, path: str | Path, *, config: Mapping[str, Any] | None = None,
               model: ArmModel | None = None, fsync: bool = True,
               sync_interval: float = SYNC_INTERVAL,
               config_update: Mapping[str, Any] | None = None,
               muscle_series: str | None = None) -> RunWriter:
        """Reopen a run file (interrupted or finished) to append more episodes.

        The file's complete episodes are copied message by message into a fresh file, which
        then atomically replaces the original; an unfinished trailing episode is dropped. The
        recorded configuration, environment and model are kept, and an ``arm26.resume``
        metadata record notes the resume. ``writer.episodes`` holds the kept summaries (in
        order, with the exact float64 ``u`` and ``J_total`` to re-tell an optimiser) and
        ``writer.n_episodes`` the next index.

        Args:
            config, model, muscle_series: if given, must equal the recorded ones (ValueError
                otherwise; a file written before muscle_series existed is "exact").
            fsync, sync_interval: as for :class:`RunWriter`.
            config_update: keys of the configuration that change with this resume (an
                experiment's larger budget: ``iters``, ``budget``); the new file records the
                updated configuration and the ``arm26.resume`` record the old values.
        """
        path = Path(path)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            run = read_run(path)
        dropped = [str(c.message) for c in caught if issubclass(c.category, RuntimeWarning)]
        for c in caught:
            if not issubclass(c.category, RuntimeWarning):
                warnings.warn_explicit(c.message, c.category, c.filename, c.lineno)
        if config is not None and _plain(dict(config)) != _plain(run.config):
            diff = sorted(k for k in set(config) | set(run.config)
                          if _plain(config.get(k)) != _plain(run.config.get(k)))
            raise ValueError(f"{path}: config differs from the recorded one in {diff}")
        rec_model = run.model()
        if model is not None and model.sha256 != rec_model.sha256:
            raise ValueError(f"{path}: model differs from the recorded one (SHA-256 "
                             f"{model.sha256[:12]} vs {rec_model.sha256[:12]})")
        if muscle_series is not None and muscle_series != run.muscle_series:
            raise ValueError(f"{path}: muscle_series {muscle_series!r} differs from the "
                             f"recorded {run.muscle_series!r}")
        new_config = dict(run.config)
        changed = {}
        if config_update:
            update = json.loads(_dumps(dict(config_update)))
            changed = {k: run.config.get(k) for k, v in update.items()
                       if run.config.get(k) != v}
            new_config.update(update)
        self = cls.__new__(cls)
        self._init_state(path, new_config, rec_model, fsync, run.muscle_series,
                         sync_interval)
        resumes = [dict(r) for r in run.resumes]
        now_env = environment()
        resumes.append({**({"config_was": _dumps(changed)} if changed else {}),
                        "resumed_utc": now_env["created_utc"],
                        "kept_episodes": str(len(run.episodes)),
                        "was_complete": "true" if run.complete else "false",
                        "dropped": "; ".join(dropped),
                        "environment": _dumps(now_env)})
        if dropped:
            warnings.warn(f"{path}: resuming an interrupted run after its {len(run.episodes)} "
                          f"complete episode(s) ({dropped[0].split('; ', 1)[-1]})",
                          RuntimeWarning, stacklevel=2)
        self._open(run.environment, resumes)
        with open(path, "rb") as f:
            for i, ep in enumerate(run.episodes):
                ref = run._index.episodes[i]
                for chunk in ref.data_chunks or [ref.chunk]:   # trajectory, viewing channels
                    groups: dict[str, tuple[list[int], list[bytes]]] = {}
                    for msg in _chunk_messages(run, f, chunk):
                        topic = run._index.channels[msg.channel_id].topic
                        if topic in self._chan and topic not in (TOPIC_RUN, TOPIC_EPISODE):
                            g = groups.setdefault(topic, ([], []))
                            g[0].append(msg.log_time)
                            g[1].append(msg.data)
                    self._mcap.chunk([(self._chan[topic], np.array(ts, dtype=np.int64), i, data)
                                      for topic, (ts, data) in groups.items()],
                                     trajectory=TOPIC_TRAJECTORY in groups)
                t0s = np.array([ep["t_start_ns"]], dtype=np.int64)
                self._mcap.chunk([(self._chan[TOPIC_EPISODE], t0s, i,
                                   [run._index.episodes[i].summary_bytes])])
                self._after_episode(ep)
                if self._tunes_on(i, int(ep.get("n_samples", 0))):
                    self._choices, self._tuned_at = {}, i
            if self._choices is not None:    # the predictors in use, as tuned back then
                self._choices = self._tune(run._stored_trajectory(self._tuned_at,
                                                                  fill=False))
        self._commit()
        return self

    def _after_episode(self, s: dict) -> None:
        """Advance the writer state past a recorded episode summary (resume)."""
        J = float(s["J_total"])
        if J < self._best[0]:
            self._best = (J, int(s["index"]))
        self.episodes.append(s)
        self._t_next_ns = int(s["t_start_ns"]) + int(round(float(s["duration"]) * 1e9)) + _GAP_NS


# =========================================================================== reader
@dataclass
class _Chunk:
    offset: int          # file offset of the chunk's compressed records
    length: int          # their byte length
    compression: str
    uncompressed_size: int
    crc: int
    channels: dict[int, list[tuple[int, int]]] = field(default_factory=dict)  # message index


@dataclass
class _EpisodeRef:
    chunk: _Chunk
    offset: int | None   # message offset inside the uncompressed chunk, if indexed
    log_time: int
    summary_bytes: bytes
    data_chunks: list[_Chunk] = field(default_factory=list)   # trajectory, viewing, in order


@dataclass
class _Index:
    channels: dict[int, Channel] = field(default_factory=dict)
    schemas: dict[int, Schema] = field(default_factory=dict)
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    attachments: dict[str, bytes] = field(default_factory=dict)
    episodes: list[_EpisodeRef] = field(default_factory=list)
    summaries: list[dict] = field(default_factory=list)
    complete: bool = False
    tail_bytes: int = 0
    unfinished: int = 0


class Run:
    """A recorded run (returned by :func:`read_run`).

    Attributes:
        path: the file.
        config: the run configuration, as given to :class:`RunWriter`.
        environment: versions and provenance (``arm26_version``, ``mujoco_version``,
            ``numpy_version``, ``git_commit``, ``created_utc``, ...).
        model_xml: the exact MJCF text; ``model_sha256`` its SHA-256.
        episodes: the summary dicts of the complete episodes, in order.
        complete: True when the file was closed properly (has its MCAP footer).
        muscle_series: where the file keeps the muscle arrays: ``"viewing"`` (only in the
            viewing channel, at :data:`VIEW_PRECISION`) or ``"exact"`` (also exactly in the
            trajectory messages; every file written before the choice existed).
        resumes: one dict per resume of the file.
        end: the ``arm26.end`` record of a closed file (status, n_episodes), else None.
    """

    def __init__(self, path: Path, index: _Index):
        self.path = path
        self._index = index
        meta = {}
        self.resumes: list[dict[str, str]] = []
        for name, m in index.metadata:
            if name == "arm26.resume":
                self.resumes.append(m)
            else:
                meta[name] = m
        self.metadata = meta
        if "arm26.config" not in meta:
            raise RecordingError(f"{path}: no arm26 run configuration (arm26.config metadata) "
                                 "found: not an arm26 run file, or cut short inside its "
                                 "header")
        try:
            self.config: dict = _unplain(json.loads(meta["arm26.config"]["config"]))
        except (KeyError, ValueError) as exc:
            raise RecordingError(f"{path}: corrupted arm26.config metadata: {exc}") from None
        self.format = meta["arm26.config"].get("format", "")
        if not self.format.startswith("arm26.run/"):
            raise RecordingError(f"{path}: unknown format {self.format!r}")
        self.environment: dict[str, str] = dict(meta.get("arm26.environment", {}))
        self.muscle_series: str = meta.get("arm26.recording", {}).get("muscle_series", "exact")
        self.end: dict[str, str] | None = meta.get("arm26.end")
        model_meta = meta.get("arm26.model", {})
        name = model_meta.get("attachment", MODEL_ATTACHMENT)
        if name not in index.attachments:
            raise RecordingError(f"{path}: the model attachment {name!r} is missing")
        xml_bytes = index.attachments[name]
        self.model_sha256 = hashlib.sha256(xml_bytes).hexdigest()
        if model_meta.get("sha256") and model_meta["sha256"] != self.model_sha256:
            raise RecordingError(f"{path}: corrupted: the embedded model does not match its "
                                 "recorded SHA-256")
        self.model_xml = xml_bytes.decode()
        self.episodes: list[dict] = index.summaries
        self.complete = index.complete
        self._model: ArmModel | None = None

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return (f"Run({str(self.path)!r}, episodes={len(self.episodes)}, "
                f"complete={self.complete})")

    def model(self) -> ArmModel:
        """The ArmModel compiled from the embedded MJCF (cached)."""
        if self._model is None:
            self._model = load_model_from_string(self.model_xml)
        return self._model

    def best(self) -> int:
        """Index of the episode with the lowest J_total (ValueError if there is none)."""
        js = [float(e["J_total"]) for e in self.episodes]
        finite = [i for i, j in enumerate(js) if not math.isnan(j)]
        if not finite:
            raise ValueError(f"{self.path}: no episode with a J_total")
        return min(finite, key=lambda i: js[i])

    def validate(self) -> None:
        """Read and decode every trajectory (RecordingError on the first damaged one)."""
        for i in range(len(self.episodes)):
            self.trajectory(i)

    def trajectory(self, i: int, full: bool = False, *,
                   tolerance: float = VERIFY_TOLERANCE) -> Trajectory:
        """The Trajectory of episode ``i``, read from the file on demand.

        As stored (default): ``t``, ``q``, ``qd``, ``qdd``, ``hand``, ``hand_vel``, ``tau``,
        ``u`` exact at every sample (every cost, task constraint and movement measure recomputes
        exactly from them); the muscle arrays (``gamma``, ``act``, ``l_ce``, ``v_ce``,
        ``l_mtu``, ``f_mtu``) at every ``traj.meta["muscle_every"]``-th sample (100 Hz; their
        times: :func:`muscle_time`): exact in an ``"exact"`` file; in a ``"viewing"`` file
        ``gamma``, ``act``, ``l_ce`` and ``f_mtu`` as the viewing channel shows them, to
        ``traj.meta["muscle_precision"]`` (:data:`VIEW_PRECISION`), ``v_ce`` and ``l_mtu``
        NaN (not recorded).

        ``full=True``: the episode re-simulated from the embedded MJCF, the logged u and the
        logged settings, checked against every stored array (RecordingError if anything differs
        by more than ``tolerance``, the muscle arrays of a "viewing" file by more than their
        precision, or the status or length differ): every array at every sample, exactly.
        Costs a simulation (~30 ms).
        """
        traj = self._stored_trajectory(i)
        if not full:
            return traj
        fresh = resimulate(self.model(), traj)
        diff, where = compare_trajectories(traj, fresh)
        if not diff <= tolerance:
            raise RecordingError(f"{self.path}: episode {i}: the re-simulation differs from "
                                 f"the recording by {diff:.3g} in {where} (tolerance "
                                 f"{tolerance:g}{_precision_note(traj)}): different "
                                 "simulator, settings or a damaged recording")
        return fresh

    def _stored_trajectory(self, i: int, fill: bool = True) -> Trajectory:
        n = len(self.episodes)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: episode {i} out of range (0..{n - 1})")
        ref = self._index.episodes[i % n]
        with open(self.path, "rb") as f:
            data = _read_chunk(self.path, f, ref.chunk)
            msg = None
            if ref.offset is not None:
                msg = _message_at(data, ref.offset)
            if msg is None or msg.log_time != ref.log_time:
                msg = next((m for m in _parse_chunk(self.path, data, self._index)
                            if isinstance(m, Message) and m.log_time == ref.log_time
                            and self._index.channels[m.channel_id].topic == TOPIC_TRAJECTORY),
                           None)
            if msg is None:
                raise RecordingError(f"{self.path}: corrupted: trajectory of episode {i} not "
                                     "found")
            try:
                traj = decode_trajectory(msg.data)
            except (ValueError, KeyError, TypeError) as exc:
                raise RecordingError(f"{self.path}: corrupted trajectory of episode {i}: "
                                     f"{exc}") from None
            if fill and traj.meta.get("muscle_series") == "viewing":
                self._fill_muscles(i, traj, ref, f, data)
        return traj

    def _fill_muscles(self, i: int, traj: Trajectory, ref: _EpisodeRef, f, data: bytes) -> None:
        """The muscle arrays of a "viewing" episode from its /arm26/state messages."""
        state = {cid for cid, c in self._index.channels.items() if c.topic == TOPIC_STATE}
        stamps: list[int] = []
        payloads: list[bytes] = []
        for chunk in ref.data_chunks or [ref.chunk]:
            raw = data if chunk is ref.chunk else None
            entries = [e for c in state for e in chunk.channels.get(c, ())]
            if entries:
                raw = raw if raw is not None else _read_chunk(self.path, f, chunk)
                for log_time, off in entries:
                    if off + 31 > len(raw):
                        continue
                    op, length, cid = struct.unpack_from("<BQH", raw, off)
                    if op == _OP_MESSAGE and cid in state and off + 9 + length <= len(raw):
                        stamps.append(log_time)
                        payloads.append(raw[off + 31:off + 9 + length])
            elif not chunk.channels:                     # no message index: walk the chunk
                raw = raw if raw is not None else _read_chunk(self.path, f, chunk)
                for m in _parse_chunk(self.path, raw, self._index):
                    if isinstance(m, Message) and m.channel_id in state:
                        stamps.append(m.log_time)
                        payloads.append(m.data)
        k = int(traj.meta["muscle_every"])
        rows = traj.act.shape[0]
        pos = (np.array(stamps, dtype=np.int64) - ref.log_time) / (float(traj.sample_dt) * 1e9
                                                                   * k)
        r = np.rint(pos).astype(np.int64)
        keep = np.flatnonzero((np.abs(pos - r) < 1e-6) & (r >= 0) & (r < rows))
        names = traj.muscle_names
        wanted = [name for name, p in traj.meta["muscle_precision"].items() if p is not None]
        try:
            values = json.loads(b"[" + b",".join(payloads[j] for j in keep) + b"]")
            for name in wanted:
                block = np.array([[v[name][mn] for mn in names] for v in values], dtype=float)
                if block.size:
                    getattr(traj, name)[r[keep]] = block
        except (ValueError, KeyError, TypeError) as exc:
            raise RecordingError(f"{self.path}: corrupted viewing channel of episode {i}: "
                                 f"{exc}") from None


def _precision_note(traj: Trajectory) -> str:
    prec = (traj.meta or {}).get("muscle_precision") or {}
    shown = {k: p for k, p in prec.items() if p}
    if not shown:
        return ""
    return "; muscle arrays at their stored precision " + ", ".join(
        f"{k} {p:g}" for k, p in shown.items())


def _read_chunk(path: Path, f, chunk: _Chunk) -> bytes:
    f.seek(chunk.offset)
    raw = f.read(chunk.length)
    if len(raw) != chunk.length:
        raise RecordingError(f"{path}: corrupted: chunk at byte {chunk.offset} is cut short")
    try:
        if chunk.compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(
                raw, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame
            data = lz4.frame.decompress(raw)
        elif chunk.compression == "":
            data = raw
        else:
            raise RecordingError(f"{path}: unsupported chunk compression "
                                 f"{chunk.compression!r}")
    except zstandard.ZstdError as exc:
        raise RecordingError(f"{path}: corrupted chunk at byte {chunk.offset}: {exc}") from None
    except RuntimeError as exc:  # lz4
        raise RecordingError(f"{path}: corrupted chunk at byte {chunk.offset}: {exc}") from None
    if len(data) != chunk.uncompressed_size or (chunk.crc and zlib.crc32(data) != chunk.crc):
        raise RecordingError(f"{path}: corrupted chunk at byte {chunk.offset} (CRC mismatch)")
    return data


def _message_at(data: bytes, offset: int) -> Message | None:
    if offset + 9 > len(data) or data[offset] != _OP_MESSAGE:
        return None
    (length,) = struct.unpack_from("<Q", data, offset + 1)
    if offset + 9 + length > len(data) or length < 22:
        return None
    ch, seq, log, pub = struct.unpack_from("<HIQQ", data, offset + 9)
    return Message(channel_id=ch, sequence=seq, log_time=log, publish_time=pub,
                   data=data[offset + 31:offset + 9 + length])


def _parse_chunk(path: Path, data: bytes, index: _Index) -> Iterator[Any]:
    """Schemas, channels (registered into ``index``) and messages of a chunk."""
    pos, end = 0, len(data)
    while pos < end:
        if pos + 9 > end:
            raise RecordingError(f"{path}: corrupted chunk records")
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        body_end = pos + 9 + length
        if body_end > end:
            raise RecordingError(f"{path}: corrupted chunk records")
        if op == _OP_MESSAGE:
            msg = _message_at(data, pos)
            if msg is None:
                raise RecordingError(f"{path}: corrupted message record")
            yield msg
        elif op in (_OP_SCHEMA, _OP_CHANNEL):
            stream = ReadDataStream(io.BytesIO(data[pos + 9:body_end]))
            rec = Schema.read(stream) if op == _OP_SCHEMA else Channel.read(stream)
            if op == _OP_SCHEMA:
                index.schemas[rec.id] = rec
            else:
                index.channels[rec.id] = rec
            yield rec
        pos = body_end


def _chunk_messages(run: Run, f, chunk: _Chunk) -> Iterator[Message]:
    data = _read_chunk(run.path, f, chunk)
    for rec in _parse_chunk(run.path, data, run._index):
        if isinstance(rec, Message):
            yield rec


def _index_file(path: Path) -> _Index:
    """Walk the file's top-level records once: metadata, attachments, chunks, message indexes.

    Chunks holding episode summaries (or channel definitions) are decompressed; chunks holding
    trajectories are only located (read later by Run.trajectory). Stops at the footer, or at a
    record cut short by a crash.
    """
    idx = _Index()
    try:
        f = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc}") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if f.read(8) != _MCAP_MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (bad magic bytes)"
                                 if size else f"{path}: empty file, not an MCAP file")
        f.seek(max(8, size - 8))
        ends_with_magic = size >= 16 and f.read(8) == _MCAP_MAGIC
        pos = 8
        chunks: list[_Chunk] = []
        last_chunk: _Chunk | None = None
        seen_header = False
        data_end = False
        while True:
            if pos == size:
                break
            if pos + 9 > size:
                idx.tail_bytes = size - pos
                break
            f.seek(pos)
            head = f.read(9)
            op = head[0]
            (length,) = struct.unpack_from("<Q", head, 1)
            body = pos + 9
            if body + length > size:
                rest = f.read()
                if not rest.strip(b"\0") and op == 0:
                    idx.tail_bytes = size - pos
                    break
                if ends_with_magic:   # a complete file, yet a record overruns: damaged
                    raise RecordingError(f"{path}: corrupted: record at byte {pos} runs past "
                                         "the end of the file")
                idx.tail_bytes = size - pos
                break
            if op == 0:
                if not f.read(size - body).strip(b"\0"):
                    idx.tail_bytes = size - pos      # zero-filled tail (crash on some fs)
                    break
                raise RecordingError(f"{path}: corrupted: invalid record opcode 0 at byte {pos}")
            if not seen_header and op != _OP_HEADER:
                raise RecordingError(f"{path}: corrupted: first record is not an MCAP header")
            seen_header = True
            try:
                if op == _OP_CHUNK:
                    f.seek(body)
                    fixed = f.read(32)
                    _, _, usize, crc, clen = struct.unpack("<QQQII", fixed)
                    comp = f.read(clen).decode()
                    (rlen,) = struct.unpack("<Q", f.read(8))
                    roff = body + 32 + clen + 8
                    if roff + rlen > body + length:
                        raise ValueError("chunk records overrun the chunk")
                    last_chunk = _Chunk(roff, rlen, comp, usize, crc)
                    chunks.append(last_chunk)
                elif op == _OP_MESSAGE_INDEX and last_chunk is not None and not data_end:
                    f.seek(body)
                    raw = f.read(length)
                    ch, rl = struct.unpack_from("<HI", raw, 0)
                    ent = struct.unpack_from(f"<{rl // 8}Q", raw, 6)
                    last_chunk.channels[ch] = list(zip(ent[0::2], ent[1::2], strict=True))
                elif op in (_OP_METADATA, _OP_ATTACHMENT, _OP_SCHEMA, _OP_CHANNEL):
                    f.seek(body)
                    raw = f.read(length)
                    stream = ReadDataStream(io.BytesIO(raw))
                    if op == _OP_METADATA:
                        md = Metadata.read(stream)
                        idx.metadata.append((md.name, md.metadata))
                    elif op == _OP_ATTACHMENT:
                        att = Attachment.read(stream)
                        (crc,) = struct.unpack_from("<I", raw, len(raw) - 4)
                        if crc and zlib.crc32(raw[:-4]) != crc:
                            raise RecordingError(f"{path}: corrupted: attachment "
                                                 f"{att.name!r} fails its CRC")
                        idx.attachments[att.name] = att.data
                    elif op == _OP_SCHEMA:
                        s = Schema.read(stream)
                        idx.schemas.setdefault(s.id, s)
                    else:
                        c = Channel.read(stream)
                        idx.channels.setdefault(c.id, c)
                elif op == _OP_DATA_END:
                    data_end = True
                elif op == _OP_FOOTER:
                    f.seek(body + length)
                    tail = f.read(8)
                    if tail == _MCAP_MAGIC:
                        idx.complete = True
                    elif _MCAP_MAGIC.startswith(tail):      # cut inside the closing magic
                        idx.tail_bytes = size - pos
                    else:
                        raise RecordingError(f"{path}: corrupted: no MCAP magic after the "
                                             "footer")
                    break
            except RecordingError:
                raise
            except (struct.error, ValueError, McapError) as exc:
                raise RecordingError(f"{path}: corrupted record (opcode {op}) at byte {pos}: "
                                     f"{exc}") from None
            pos = body + length

        _collect_episodes(path, f, idx, chunks)
    return idx


def _collect_episodes(path: Path, f, idx: _Index, chunks: list[_Chunk]) -> None:
    """Pair every summary with its trajectory; keep the complete episodes in order."""
    def topic_of(ch: int) -> str | None:
        c = idx.channels.get(ch)
        return c.topic if c else None

    trajectories: dict[int, tuple[_Chunk, int | None]] = {}
    summaries: list[tuple[int, bytes, list[_Chunk]]] = []
    since: list[_Chunk] = []          # data chunks after the last summary
    for chunk in chunks:
        topics = {topic_of(c) for c in chunk.channels}
        if topics and not topics & {None, TOPIC_EPISODE, TOPIC_RUN}:
            # an episode's data chunk: only locate its trajectory message (read on demand)
            for c, entries in chunk.channels.items():
                if topic_of(c) == TOPIC_TRAJECTORY:
                    for log_time, off in entries:
                        trajectories[log_time] = (chunk, off)
            since.append(chunk)
            continue
        data = _read_chunk(path, f, chunk)
        kinds = set()
        for rec in _parse_chunk(path, data, idx):
            if isinstance(rec, Message):
                topic = topic_of(rec.channel_id)
                kinds.add(topic)
                if topic == TOPIC_EPISODE:
                    summaries.append((rec.log_time, rec.data, since))
                    since = []
                elif topic == TOPIC_TRAJECTORY:
                    trajectories[rec.log_time] = (chunk, None)
        if kinds and not kinds & {TOPIC_EPISODE, TOPIC_RUN}:
            since.append(chunk)       # a data chunk whose message index was cut off
    for log_time, raw, data_chunks in summaries:
        try:
            s = _unplain(json.loads(raw))
            i = int(s["index"])
            t0 = int(s["t_start_ns"])
        except (ValueError, KeyError, TypeError) as exc:
            raise RecordingError(f"{path}: corrupted episode summary: {exc}") from None
        if i != len(idx.summaries):
            raise RecordingError(f"{path}: corrupted: episode {i} found where episode "
                                 f"{len(idx.summaries)} was expected")
        if t0 not in trajectories or t0 != log_time:
            raise RecordingError(f"{path}: corrupted: no trajectory for episode {i}")
        chunk, off = trajectories.pop(t0)
        idx.summaries.append(s)
        idx.episodes.append(_EpisodeRef(chunk, off, t0, raw, data_chunks))
    idx.unfinished = len(trajectories)
    if not idx.complete:
        what = f"{len(idx.summaries)} complete episode(s) read"
        lost = []
        if idx.unfinished:
            lost.append(f"{idx.unfinished} unfinished episode(s) dropped")
        if idx.tail_bytes:
            lost.append(f"{idx.tail_bytes} trailing byte(s) of a cut-short record ignored")
        warnings.warn(f"{path}: run file is incomplete (no MCAP footer: the run was interrupted "
                      f"or is still being written); {what}"
                      + (f"; {', '.join(lost)}" if lost else ""), RuntimeWarning, stacklevel=4)


def read_run(path: str | Path, *, validate: bool = False) -> Run:
    """Open a run file written by :class:`RunWriter`.

    Indexes the file once (metadata, model, episode summaries); trajectories are read on
    demand by ``run.trajectory(i)``. A file cut short by a crash is read up to its last complete
    episode, with a ``RuntimeWarning`` naming the file.

    Args:
        validate: also read every trajectory now (CRC of every chunk, decoding), instead of
            finding a damaged episode only when it is read.

    Raises:
        FileNotFoundError: no such file.
        RecordingError: the file is not MCAP, is corrupted, or is not an arm26 run file (the
            message names the file and the problem).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"run file not found: {path}")
    run = Run(path, _index_file(path))
    if validate:
        run.validate()
    return run

