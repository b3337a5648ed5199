"""A Trajectory as one binary message (``/arm26/trajectory``) and back, exactly.

``ARM26TRJ``, a little-endian uint32 header length, a JSON header (schema
``arm26.TrajectoryHeader``), then the columns: float64 time series as pcodec blobs (lossless
for every bit pattern), the others raw. hand, hand_vel, tau are stored as residuals against
their prediction from q, qd, qdd, q and qd against the integral of their derivative
(predict.py), the muscle arrays of a "viewing" message as round(x 10^d); a CRC-32 of the
decoded arrays guards the decoding (docs/recording.md, "The trajectory message").
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import fields

import numba
import numpy as np
from pcodec import ChunkConfig, DeltaSpec
from pcodec import standalone as pco

from ..trajectory import TIME_SERIES, Trajectory
from . import predict
from .common import (
    MUSCLE_DECIMALS,
    MUSCLE_FIELDS,
    VIEW_PRECISION,
    _plain,
    _unplain,
    check_muscle_series,
    muscle_every,
)

MAGIC = b"ARM26TRJ"
VERSION = 5
#: pcodec's level and the order of the differences it takes, measured on the default run
#: (docs/recording.md): level 6 is within 1 % of level 8 at 3/4 of its time and 5-10 %
#: smaller than level 4; residuals without differences; other arrays pcodec's own choice.
PCODEC_LEVEL = 6
_DELTA_ORDER = {"qdd": 3, "t": 4, **dict.fromkeys(MUSCLE_FIELDS, 2), "residual": 0}
_CONFIGS = {k: ChunkConfig(compression_level=PCODEC_LEVEL, delta_spec=DeltaSpec.try_consecutive(
    d) if d else DeltaSpec.no_op()) for k, d in _DELTA_ORDER.items()}
_AUTO = ChunkConfig(compression_level=PCODEC_LEVEL)
_SIGN_OFF = np.int64(0x7FFFFFFFFFFFFFFF)
_MISSING = np.iinfo(np.int64).min          # a quantized value that is not a finite number
#: the integral predictions: field -> its derivative
_INTEGRALS = {"q": "qd", "qd": "qdd"}
#: meta keys a decoded trajectory gains (they describe the storage, not the simulation).
STORAGE_META = ("muscle_every", "muscle_series", "muscle_precision")


def _ordered(x: np.ndarray) -> np.ndarray:
    """float64 bit patterns as int64 ordered like the floats (an involution on int64)."""
    i = np.ascontiguousarray(x).view(np.int64)
    return i ^ ((i >> 63) & _SIGN_OFF)


@numba.njit(cache=True)
def _integrate(r, steps):  # pragma: no cover (compiled)
    """The inverse of the integral residuals: y[i] has the ordered bits of p[i] plus r[i],
    p[i] = y[i-1] + steps[i] (0 where that is not finite, and at i = 0): one addition per
    sample, as the encoder computed it with numpy."""
    n, k = r.shape
    y = np.empty((n, k))
    bits = np.zeros(1, np.int64)
    value = bits.view(np.float64)
    for c in range(k):
        for i in range(n):
            p = y[i - 1, c] + steps[i, c] if i else 0.0
            value[0] = p if np.isfinite(p) else 0.0
            o = (bits[0] ^ ((bits[0] >> 63) & 0x7FFFFFFFFFFFFFFF)) + r[i, c]
            bits[0] = o ^ ((o >> 63) & 0x7FFFFFFFFFFFFFFF)
            y[i, c] = value[0]
    return y


def _muscle_rows(traj: Trajectory) -> tuple[int, bool]:
    """(row step k of the muscle arrays to store, whether to subsample by k): True for arrays
    at every sample, False for arrays on the grid of k already (a trajectory read back)."""
    rows = {np.shape(getattr(traj, f))[:1] for f in MUSCLE_FIELDS}
    if rows == {(traj.n,)}:
        return muscle_every(traj.sample_dt), True
    k = int((traj.meta or {}).get("muscle_every", 0))
    if k >= 1 and rows == {(len(range(0, traj.n, k)),)}:
        return k, False
    raise ValueError(f"muscle arrays have {sorted(rows)} rows; expected {traj.n} (one per "
                     "sample) or the rows of meta['muscle_every']")


def _dequantized(ints: np.ndarray, d: int) -> np.ndarray:
    return np.where(ints == _MISSING, np.nan, ints / 10.0 ** d)


@np.errstate(invalid="ignore", over="ignore")
def _stored(name: str, a: np.ndarray, arrays: dict, pred: dict, integral: bool, h: float,
            viewing: bool) -> tuple[dict, np.ndarray, np.ndarray, ChunkConfig]:
    """(what the column adds to its header entry, the series stored, the values decoded,
    the pcodec configuration) of array ``name``."""
    if viewing and name in MUSCLE_DECIMALS and a.dtype == np.float64:
        d = MUSCLE_DECIMALS[name]
        v = np.rint(a * 10.0 ** d)
        ints = np.where(np.abs(v) < 2.0 ** 53, v, _MISSING).astype(np.int64)
        return {"decimals": d}, ints, _dequantized(ints, d), _CONFIGS[name]
    if name in pred and pred[name].shape == a.shape:
        return {"predictor": name}, _ordered(a) - _ordered(pred[name]), a, _CONFIGS["residual"]
    if name in _INTEGRALS and integral:
        p = np.zeros_like(a)
        p[1:] = a[:-1] + predict.integral_steps(arrays[_INTEGRALS[name]], h)[1:]
        r = _ordered(a) - _ordered(np.where(np.isfinite(p), p, 0.0))
        return {"predictor": "integral", "of": _INTEGRALS[name]}, r, a, _CONFIGS["residual"]
    return {}, a, a, _CONFIGS.get(name, _AUTO)


def encode_trajectory(traj: Trajectory, index: int = 0, consts: dict | None = None, *,
                      muscle_series: str = "exact") -> bytes:
    """The message of ``traj`` (module docstring). ``consts``: :func:`predict.constants` of
    the model (None: no kinematic predictions). ``muscle_series="viewing"`` stores gamma, act,
    l_ce, f_mtu to :data:`MUSCLE_DECIMALS` (within :data:`VIEW_PRECISION`), not v_ce, l_mtu."""
    check_muscle_series(muscle_series)
    n, h, viewing = traj.n, float(traj.sample_dt), muscle_series == "viewing"
    every, subsample = _muscle_rows(traj)
    implicit = n == 0 or (h > 0 and np.array_equal(np.asarray(traj.t, np.float64).view(np.int64),
                                                    (np.arange(n) * h).view(np.int64)))
    arrays, scalars, tuples = {}, {}, []
    for f in fields(traj):
        v = getattr(traj, f.name)
        if not isinstance(v, np.ndarray):
            if f.name == "meta" and isinstance(v, dict):
                v = {k: x for k, x in v.items() if k not in STORAGE_META}
            if isinstance(v, tuple):
                tuples.append(f.name)
            scalars[f.name] = v
        elif v.dtype.kind not in "fiub":
            raise TypeError(f"Trajectory.{f.name}: cannot record dtype {v.dtype}")
        elif not ((f.name == "t" and implicit)
                  or (viewing and f.name in MUSCLE_FIELDS and f.name not in MUSCLE_DECIMALS)):
            a = v[::every] if f.name in MUSCLE_FIELDS and subsample else v
            arrays[f.name] = np.ascontiguousarray(a.astype(a.dtype.newbyteorder("<"), copy=False))
    # the predictions read q, qd, qdd as (n, 2) float64 arrays; the integrals need a time step
    arm = all(k in arrays and arrays[k].dtype == np.float64 and arrays[k].shape == (n, 2)
              for k in ("q", "qd", "qdd"))
    pred = predict.predict(consts, arrays["q"], arrays["qd"], arrays["qdd"]) if (
        consts and arm) else {}
    columns, blobs, crc = [], [], 0
    for name, a in arrays.items():
        how, s, a, config = _stored(name, a, arrays, pred, arm and h > 0, h, viewing)
        crc = zlib.crc32(np.ascontiguousarray(a), crc)
        series = name in TIME_SERIES and a.dtype == np.float64 and a.ndim >= 1
        blob = pco.simple_compress(np.ascontiguousarray(s.reshape(len(a), -1).T).ravel()
                                   if a.size else s.ravel(), config) if series else a.tobytes()
        columns.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), **how,
                        "codec": "pcodec" if series else "raw", "sizes": [len(blob)]})
        blobs.append(blob)
    header = {"version": VERSION, "index": int(index), "n": n,
              "time": "implicit" if implicit else "column", "muscle_every": every,
              "muscles": muscle_series, "muscle_rows": len(range(0, n, every)),
              "muscle_precision": (VIEW_PRECISION if viewing
                                   else dict.fromkeys(MUSCLE_FIELDS, 0.0)),
              "columns": columns, "fields": _plain(scalars), "tuple_fields": tuples,
              **({"predict": consts} if pred else {}), "crc32": crc}
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    return b"".join([MAGIC, struct.pack("<I", len(head)), head, *blobs])


def trajectory_header(data: bytes) -> tuple[dict, int]:
    """(header, offset of the first column) of a trajectory message."""
    if len(data) < 12 or data[:8] != MAGIC:
        raise ValueError("not an arm26 trajectory message")
    (size,) = struct.unpack_from("<I", data, 8)
    header = json.loads(data[12:12 + size])
    if header.get("version") != VERSION:
        raise ValueError(f"trajectory message version {header.get('version')!r}, this "
                         f"reader decodes version {VERSION}")
    return header, 12 + size


def decode_trajectory(data: bytes) -> Trajectory:
    """The Trajectory of a message: the arrays as stored (the muscle arrays at their 100 Hz
    rows; NaN where not stored: v_ce and l_mtu of a "viewing" message)."""
    header, pos = trajectory_header(data)
    n, cols, f = int(header["n"]), header["columns"], dict(header["fields"])
    arrays: dict[str, np.ndarray] = {}
    for col in cols:
        shape, dtype, (size,) = tuple(col["shape"]), np.dtype(col["dtype"]), col["sizes"]
        blob, pos = data[pos:pos + size], pos + size
        if col["codec"] == "raw":
            a = np.frombuffer(blob, dtype=dtype).reshape(shape).copy()
        else:                                        # the series one after the other
            s = pco.simple_decompress(blob)
            s = np.zeros(0, np.int64 if {"predictor", "decimals"} & set(col) else dtype) \
                if s is None else s
            a = s.reshape(int(np.prod(shape[1:])), shape[0]).T.reshape(shape).copy()
        arrays[col["name"]] = _dequantized(a, col["decimals"]) if "decimals" in col else a
    h = float(_unplain(f.get("sample_dt")))
    for col in reversed(cols):                       # qd (from qdd) before q (from qd)
        if col.get("predictor") == "integral":
            steps = predict.integral_steps(arrays[col["of"]], h)
            arrays[col["name"]] = _integrate(arrays[col["name"]], steps)
    if header.get("predict"):
        pred = predict.predict(header["predict"], arrays["q"], arrays["qd"], arrays["qdd"])
        for col in cols:
            if col.get("predictor") in pred:
                bits = arrays[col["name"]] + _ordered(pred[col["predictor"]])
                arrays[col["name"]] = _ordered(bits).view(np.float64)
    crc = 0
    for a in arrays.values():
        crc = zlib.crc32(np.ascontiguousarray(a), crc)
    if crc != header["crc32"]:
        raise ValueError("the decoded arrays fail their CRC-32")
    for name in header["tuple_fields"]:
        f[name] = tuple(f[name])
    f["meta"] = {**_unplain(f.get("meta") or {}), "muscle_every": header["muscle_every"],
                 "muscle_series": header["muscles"],
                 "muscle_precision": dict(header["muscle_precision"])}
    for key in ("settle_time", "dt", "sample_dt", "duration"):
        f[key] = _unplain(f.get(key))
    if "t" not in arrays:
        arrays["t"] = np.arange(n) * float(f["sample_dt"])
    for name in MUSCLE_FIELDS:
        arrays.setdefault(name, np.full((header["muscle_rows"], len(f["muscle_names"])),
                                        np.nan))
    return Trajectory(**arrays, **f)
