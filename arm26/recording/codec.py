"""A Trajectory as one binary message (``/arm26/trajectory``) and back, exactly.

Layout: the 8 bytes ``ARM26TRJ``, a little-endian uint32 header length, a JSON header (schema
``arm26.TrajectoryHeader``: ``version`` 4, ``n``, ``time``, ``muscle_every``, ``muscles``,
``muscle_rows``, ``muscle_precision``, ``columns``, ``fields``, ``predict``, ``crc32``), then
each column's bytes. Every float64 time series is stored series by series (an (n, 2) array as 2
series of n values), each compressed by pcodec (lossless for every float64 bit pattern: NaN
payloads, infinities, -0.0, denormals); hand, hand_vel and tau as the int64 difference between
their ordered bits and those of their prediction from q, qd, qdd (predict.py), which pcodec
compresses to a few bits per value. Other arrays (u, u0, non-float64 arrays) are stored raw.
A CRC-32 of the decoded arrays' bytes guards the decoding (a prediction computed differently,
a damaged column).
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Mapping
from dataclasses import fields

import numpy as np
from pcodec import ChunkConfig, DeltaSpec
from pcodec import standalone as pco

from ..trajectory import TIME_SERIES, Trajectory
from . import predict
from .common import (
    FULL_RATE_FIELDS,
    MUSCLE_FIELDS,
    MUSCLE_SERIES,
    VIEW_PRECISION,
    _plain,
    _unplain,
    muscle_every,
)

MAGIC = b"ARM26TRJ"
VERSION = 4
#: pcodec's settings, measured on the default run's episodes (docs/recording.md): level 4 is
#: within 3 % of level 8's size at a fifth of its time; the 500 Hz float series with
#: 4th-order differences (pcodec's automatic choice costs 25 % more time for 1.5 % fewer
#: bytes), the residuals of the predictions without, the 100 Hz muscle series automatic.
PCODEC_LEVEL = 4
_FLOATS = ChunkConfig(compression_level=PCODEC_LEVEL, delta_spec=DeltaSpec.try_consecutive(4))
_RESIDUALS = ChunkConfig(compression_level=PCODEC_LEVEL, delta_spec=DeltaSpec.no_op())
_AUTO = ChunkConfig(compression_level=PCODEC_LEVEL)
_SIGN_OFF = np.int64(0x7FFFFFFFFFFFFFFF)
#: meta keys a decoded trajectory gains (they describe the storage, not the simulation).
STORAGE_META = ("muscle_every", "muscle_series", "muscle_precision")


def _ordered(x: np.ndarray) -> np.ndarray:
    """float64 bit patterns as int64 ordered like the floats (an involution on int64)."""
    i = np.ascontiguousarray(x).view(np.int64)
    return i ^ ((i >> 63) & _SIGN_OFF)


def _muscle_step(traj: Trajectory) -> int:
    """Row step of the muscle arrays to store: k > 0 subsample by k, -k already on the grid
    of step k (a trajectory read from a run file)."""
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


def _arm(arrays: Mapping[str, np.ndarray], n: int) -> bool:
    """Whether q, qd, qdd are the (n, 2) float64 arrays the predictions read."""
    return all(k in arrays and arrays[k].dtype == np.float64 and arrays[k].shape == (n, 2)
               for k in ("q", "qd", "qdd"))


def encode_trajectory(traj: Trajectory, index: int = 0, consts: dict | None = None, *,
                      muscle_series: str = "exact") -> bytes:
    """The message of ``traj`` (module docstring). ``consts``: :func:`predict.constants` of
    the model (None: no predictions). ``muscle_series="viewing"`` leaves the muscle arrays
    out (the run file's /arm26/state holds them to :data:`VIEW_PRECISION`)."""
    if muscle_series not in MUSCLE_SERIES:
        raise ValueError(f"muscle_series must be one of {MUSCLE_SERIES}, got "
                         f"{muscle_series!r}")
    n = traj.n
    step = _muscle_step(traj)
    every = abs(step)
    implicit = n == 0 or (traj.sample_dt > 0 and np.array_equal(
        np.asarray(traj.t, dtype=np.float64).view(np.int64),
        (np.arange(n) * float(traj.sample_dt)).view(np.int64)))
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
                  or (f.name in MUSCLE_FIELDS and muscle_series == "viewing")):
            a = v[::every] if f.name in MUSCLE_FIELDS and step > 0 else v
            arrays[f.name] = np.ascontiguousarray(a.astype(a.dtype.newbyteorder("<"), copy=False))
    pred = predict.predict(consts, arrays["q"], arrays["qd"], arrays["qdd"]) if (
        consts and _arm(arrays, n)) else {}
    columns, blobs, crc = [], [], 0
    for name, a in arrays.items():
        crc = zlib.crc32(a, crc)
        col = {"name": name, "dtype": a.dtype.str, "shape": list(a.shape)}
        if name in TIME_SERIES and a.dtype == np.float64 and a.ndim >= 1:
            if name in pred and pred[name].shape == a.shape:
                col["predictor"] = name
                a = _ordered(a) - _ordered(pred[name])
            series = a.reshape(a.shape[0], int(np.prod(a.shape[1:]))).T
            config = (_RESIDUALS if "predictor" in col else _FLOATS
                      if name in FULL_RATE_FIELDS else _AUTO)
            parts = [pco.simple_compress(np.ascontiguousarray(s), config) for s in series]
            col.update(codec="pcodec", sizes=[len(p) for p in parts])
        else:
            parts = [a.tobytes()]
            col.update(codec="raw", sizes=[len(parts[0])])
        columns.append(col)
        blobs += parts
    header = {"version": VERSION, "index": int(index), "n": n,
              "time": "implicit" if implicit else "column", "muscle_every": every,
              "muscles": muscle_series, "muscle_rows": len(range(0, n, every)),
              "muscle_precision": (VIEW_PRECISION if muscle_series == "viewing"
                                   else dict.fromkeys(MUSCLE_FIELDS, 0.0)),
              "columns": columns, "fields": _plain(scalars), "tuple_fields": tuples,
              "predict": consts if pred else None, "crc32": crc}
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
    rows; NaN in a "viewing" message, which the run file's reader fills in)."""
    header, pos = trajectory_header(data)
    n, rows = int(header["n"]), int(header["muscle_rows"])
    arrays: dict[str, np.ndarray] = {}
    for col in header["columns"]:
        shape, dtype = tuple(col["shape"]), np.dtype(col["dtype"])
        parts = []
        for size in col["sizes"]:
            parts.append(data[pos:pos + size])
            pos += size
        if col["codec"] == "raw":
            a = np.frombuffer(parts[0], dtype=dtype).reshape(shape).copy()
        else:
            empty = np.zeros(0, np.int64 if "predictor" in col else dtype)
            series = [empty if s is None else s for s in map(pco.simple_decompress, parts)]
            a = np.stack(series, axis=1).reshape(shape) if series else np.zeros(shape, dtype)
        arrays[col["name"]] = a
    if header["predict"]:
        pred = predict.predict(header["predict"], arrays["q"], arrays["qd"], arrays["qdd"])
        for col in header["columns"]:
            if "predictor" in col:
                bits = arrays[col["name"]] + _ordered(pred[col["predictor"]])
                arrays[col["name"]] = _ordered(bits).view(np.float64)
    crc = 0
    for a in arrays.values():
        crc = zlib.crc32(np.ascontiguousarray(a), crc)
    if crc != header["crc32"]:
        raise ValueError("the decoded arrays fail their CRC-32")
    f = dict(header["fields"])
    for name in header["tuple_fields"]:
        f[name] = tuple(f[name])
    f["meta"] = {**_unplain(f.get("meta") or {}), "muscle_every": header["muscle_every"],
                 "muscle_series": header["muscles"],
                 "muscle_precision": dict(header["muscle_precision"])}
    for key in ("settle_time", "dt", "sample_dt", "duration"):
        f[key] = _unplain(f.get(key))
    if "t" not in arrays:
        arrays["t"] = np.arange(n) * float(f["sample_dt"])
    nm = len(f["muscle_names"])
    for name in MUSCLE_FIELDS:
        arrays.setdefault(name, np.full((rows, nm), np.nan))
    return Trajectory(**arrays, **f)
