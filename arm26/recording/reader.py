"""read_run and Run: a run file read back, on ``mcap.reader``.

A closed file is indexed from its summary section (``SeekingReader.get_summary``, once the
footer's CRC of it checks): the chunk offsets stay right when a chunk is damaged. Other
files (a run killed, a disk full, a damaged summary section) are indexed by :func:`_scan`,
what mcap's readers cannot do: a walk over the record headers up to the first incomplete
record. Only the episode summaries are decoded up front, trajectories when asked for. Every
chunk is checked against its CRC when read, every trajectory against the CRC-32 of its
arrays: damage raises :class:`RecordingError` naming the episode, never wrong numbers.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import struct
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Metadata
from mcap.stream_reader import get_chunk_data_stream

from ..model import ArmModel, load_model_from_string
from ..trajectory import Trajectory
from .codec import decode_trajectory, trajectory_header
from .common import (
    MODEL_ATTACHMENT,
    READABLE,
    TOPIC_EPISODE,
    TOPIC_RUN,
    TOPIC_STATE,
    TOPIC_TRAJECTORY,
    RecordingError,
    _unplain,
    message_value,
)
from .verify import VERIFY_TOLERANCE, compare_trajectories, precision_note, resimulate

_MAGIC = b"\x89MCAP0\r\n"
#: What damaged bytes raise in mcap, zstd, pcodec (RuntimeError), json and numpy.
_ERRORS = (McapError, ValueError, KeyError, TypeError, IndexError, struct.error, EOFError,
           zlib.error, zstandard.ZstdError, RuntimeError)


@dataclass
class _Chunk:
    offset: int                          # of the chunk record
    channels: set[int]                   # channel ids of its message indexes (may be empty)


@dataclass
class _Episode:
    summary_chunk: _Chunk
    log_time: int
    data: list[_Chunk] = field(default_factory=list)    # trajectory, viewing


@dataclass
class _Index:
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: dict[str, bytes] = field(default_factory=dict)
    chunks: list[_Chunk] = field(default_factory=list)
    complete: bool = False
    note: str = ""                       # why the file is not complete


def _chunk_messages(f, chunk: _Chunk, channels: dict | None = None
                    ) -> list[tuple[int, int, bytes]]:
    """(channel id, log time, data) of a chunk's messages (its Channel records into
    ``channels``): the chunk record's lengths checked against each other (mcap's parser
    accepts a records length beyond the record, and zstd ignores what follows a frame), mcap's
    decompression and CRC check, then a plain walk of the records (mcap's ``breakup_chunk``
    builds a Message object field by field, ~10 ms per viewing chunk)."""
    f.seek(chunk.offset)
    op, length = struct.unpack("<BQ", f.read(9))
    body = f.read(length) if op == Opcode.CHUNK and length < 1 << 40 else b""
    rec = Chunk.read(ReadDataStream(io.BytesIO(body))) if len(body) == length else None
    at = 32 + len(rec.compression.encode()) if rec else 0
    if rec is None or struct.unpack_from("<Q", body, at)[0] != length - at - 8:
        raise McapError(f"damaged chunk record at byte {chunk.offset}")
    stream, size = get_chunk_data_stream(rec, validate_crc=True)
    data = stream.read(size)
    out, pos = [], 0
    while pos < size:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == Opcode.MESSAGE:
            channel, _, log_time = struct.unpack_from("<HIQ", data, pos + 9)
            out.append((channel, log_time, data[pos + 31:pos + 9 + length]))
        elif op == Opcode.CHANNEL and channels is not None:
            c = Channel.read(ReadDataStream(io.BytesIO(data[pos + 9:pos + 9 + length])))
            channels[c.id] = c
        pos += 9 + length
    if pos != size:
        raise McapError("chunk records overrun the chunk")
    return out


def _from_summary(f, size: int) -> _Index | None:
    """The index of a closed file with an intact summary section, else None."""
    if size < 8 + 9 + 20 + 8:
        return None
    f.seek(size - 8 - 20)
    summary_start, _, crc = struct.unpack("<QQI", f.read(20))
    f.seek(size - 8 - 29)
    if f.read(1) != bytes([Opcode.FOOTER]) or not 8 <= summary_start < size:
        return None
    f.seek(summary_start)
    if crc and zlib.crc32(f.read(size - 12 - summary_start)) != crc:
        return None
    f.seek(0)
    reader = SeekingReader(f)
    summary = reader.get_summary()
    if summary is None:
        return None
    return _Index(channels=dict(summary.channels), metadata=list(reader.iter_metadata()),
                  attachments={a.name: a.data for a in reader.iter_attachments()},
                  chunks=[_Chunk(c.chunk_start_offset, set(c.message_index_offsets))
                          for c in summary.chunk_indexes], complete=True)


def _scan(f, size: int) -> _Index:
    """Index a file by walking its records, up to the first one cut short."""
    idx = _Index()
    pos = 8
    f.seek(pos)
    while True:
        head = f.read(9)
        if len(head) < 9:
            if pos < size:
                idx.note = f"cut short inside a record header at byte {pos}"
            break
        op, length = struct.unpack("<BQ", head)
        if pos + 9 + length > size:
            idx.note = f"cut short in a record at byte {pos} ({size - pos} of {9 + length} bytes)"
            break
        if op == Opcode.CHUNK:
            idx.chunks.append(_Chunk(pos, set()))
        elif op == Opcode.MESSAGE_INDEX and idx.chunks:
            idx.chunks[-1].channels.add(struct.unpack("<H", f.read(2))[0])
        elif op == Opcode.METADATA:
            idx.metadata.append(Metadata.read(ReadDataStream(io.BytesIO(f.read(length)))))
        elif op == Opcode.ATTACHMENT:
            rec = Attachment.read(ReadDataStream(io.BytesIO(f.read(length))))
            idx.attachments[rec.name] = rec.data
        elif op in (Opcode.DATA_END, Opcode.FOOTER):
            idx.note = "its summary section is damaged"
            break
        elif op not in (Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL):
            raise McapError(f"unexpected record (opcode {op:#x}) at byte {pos}")
        pos += 9 + length
        f.seek(pos)
    for chunk in idx.chunks:                    # channels are in the first chunk(s)
        if not idx.channels or not chunk.channels:
            chunk.channels.update(c for c, _, _ in _chunk_messages(f, chunk, idx.channels))
    return idx


def _index_file(path: Path) -> _Index:
    try:
        f = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise RecordingError(f"{path}: cannot open: {exc}") from None
    with f:
        size = f.seek(0, io.SEEK_END)
        f.seek(0)
        if size == 0:
            raise RecordingError(f"{path}: empty file: not an MCAP file")
        if f.read(8) != _MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (no MCAP magic)")
        try:
            return _from_summary(f, size) or _scan(f, size)
        except _ERRORS as exc:
            raise RecordingError(f"{path}: corrupted MCAP file: {exc}") from None


class Run:
    """A recorded run (returned by :func:`read_run`).

    Attributes: ``path``; ``config`` (as given to RunWriter); ``environment``; ``model_xml``
    (the exact MJCF) and ``model_sha256``; ``episodes`` (the summaries of the complete
    episodes, in order); ``complete`` (closed properly); ``muscle_series`` ("viewing" or
    "exact"); ``resumes`` (one dict per resume); ``end`` (the arm26.end record, or None).
    """

    def __init__(self, path: Path, index: _Index):
        self.path, self._index = path, index
        meta: dict[str, dict[str, str]] = {}
        self.resumes: list[dict[str, str]] = []
        for m in index.metadata:
            if m.name == "arm26.resume":
                self.resumes.append(dict(m.metadata))
            else:
                meta[m.name] = dict(m.metadata)
        self.metadata = meta
        if "arm26.config" not in meta:
            raise RecordingError(f"{path}: no arm26 run configuration (arm26.config metadata) "
                                 "found: not an arm26 run file, or cut short inside its "
                                 "header")
        self.format = meta["arm26.config"].get("format", "")
        if self.format not in READABLE:
            raise RecordingError(
                f"{path}: file format {self.format or 'unknown'!r}; this version of arm26 "
                f"reads {' and '.join(READABLE)} only. Re-run the experiment to record it "
                "again, or read the file with the arm26 release that wrote it (format "
                "arm26.run/3: the recorder kept in tools/recording_v3_baseline.py)")
        try:
            self.config: dict = _unplain(json.loads(meta["arm26.config"]["config"]))
        except (KeyError, ValueError) as exc:
            raise RecordingError(f"{path}: corrupted arm26.config metadata: {exc}") from None
        self.environment = dict(meta.get("arm26.environment", {}))
        self.muscle_series = meta.get("arm26.recording", {}).get("muscle_series", "exact")
        self.end = meta.get("arm26.end")
        model_meta = meta.get("arm26.model", {})
        xml = index.attachments.get(model_meta.get("attachment", MODEL_ATTACHMENT))
        if xml is None:
            raise RecordingError(f"{path}: the model attachment is missing")
        self.model_sha256 = hashlib.sha256(xml).hexdigest()
        if model_meta.get("sha256") != self.model_sha256:
            raise RecordingError(f"{path}: corrupted: the embedded model does not match its "
                                 "recorded SHA-256")
        self.model_xml = xml.decode()
        self._model: ArmModel | None = None
        self._refs: list[_Episode] = []
        self.episodes: list[dict] = []
        self._read_summaries()
        self.complete = index.complete

    def _topic(self, cid: int) -> str | None:
        c = self._index.channels.get(cid)
        return c.topic if c else None

    def _read_summaries(self) -> None:
        """The summary of every episode whose summary chunk is in the file."""
        pending: list[_Chunk] = []
        with open(self.path, "rb") as f:
            for chunk in self._index.chunks:
                topics = {self._topic(c) for c in chunk.channels}
                if topics == {TOPIC_RUN}:
                    self._check_config(f, chunk)
                    continue
                if TOPIC_EPISODE not in topics:
                    pending.append(chunk)
                    continue
                k = len(self.episodes)
                try:
                    _, log_time, data = _chunk_messages(f, chunk)[0]
                    summary = message_value(data)
                    if summary.get("index") != k:
                        raise ValueError(f"summary of episode {summary.get('index')!r}")
                except _ERRORS as exc:
                    raise RecordingError(f"{self.path}: episode {k}: damaged summary "
                                         f"({exc or 'no message'})") from None
                self.episodes.append(summary)
                self._refs.append(_Episode(chunk, log_time, pending))
                pending = []
        self._tail = len(pending)

    def _check_config(self, f, chunk: _Chunk) -> None:
        """The metadata (no CRC in MCAP) against /arm26/run (in a chunk with its CRC)."""
        try:
            run = message_value(_chunk_messages(f, chunk)[0][2])
        except _ERRORS as exc:
            raise RecordingError(f"{self.path}: damaged /arm26/run message ({exc})") from None
        if run.get("config_json") != self.metadata["arm26.config"]["config"]:
            raise RecordingError(f"{self.path}: corrupted: the arm26.config metadata differs "
                                 "from the configuration in /arm26/run")

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return f"Run({str(self.path)!r}, episodes={len(self)}, complete={self.complete})"

    def model(self) -> ArmModel:
        """The ArmModel compiled from the embedded MJCF (cached)."""
        if self._model is None:
            self._model = load_model_from_string(self.model_xml)
        return self._model

    def best(self) -> int:
        """Index of the episode with the lowest J_total (ValueError if there is none)."""
        js = [float(e.get("J_total", math.nan)) for e in self.episodes]
        finite = [i for i, j in enumerate(js) if not math.isnan(j)]
        if not finite:
            raise ValueError(f"{self.path}: no episode with a J_total")
        return min(finite, key=lambda i: js[i])

    def validate(self) -> None:
        """Read and decode every trajectory; RecordingError naming every damaged episode."""
        damaged = []
        for i in range(len(self)):
            try:
                self.trajectory(i)
            except RecordingError as exc:
                damaged.append(str(exc).removeprefix(f"{self.path}: "))
        if damaged:
            raise RecordingError(f"{self.path}: {len(damaged)} damaged episode(s): "
                                 + "; ".join(damaged))

    def messages(self, i: int) -> list[tuple[str, int, bytes]]:
        """(topic, log time, data) of every message of episode ``i``, in file order: the
        trajectory and viewing chunks, then the summary."""
        ref = self._refs[i]
        out = []
        try:
            with open(self.path, "rb") as f:
                for chunk in [*ref.data, ref.summary_chunk]:
                    out += [(self._topic(c), t, d) for c, t, d in _chunk_messages(f, chunk)]
        except _ERRORS as exc:
            raise RecordingError(f"{self.path}: episode {i}: damaged ({exc})") from None
        return out

    def trajectory(self, i: int, full: bool = False, *,
                   tolerance: float = VERIFY_TOLERANCE) -> Trajectory:
        """The Trajectory of episode ``i``, read on demand.

        As stored: ``t``, ``q``, ``qd``, ``qdd``, ``hand``, ``hand_vel``, ``tau``, ``u``
        exact at every sample; the muscle arrays at every ``meta["muscle_every"]``-th sample
        (100 Hz): exact in an "exact" file, in a "viewing" file ``gamma``, ``act``, ``l_ce``,
        ``f_mtu`` to ``meta["muscle_precision"]`` and ``v_ce``, ``l_mtu`` NaN.
        ``full=True``: re-simulated from the embedded MJCF and checked against every stored
        array (RecordingError beyond ``tolerance``): every array at every sample.
        """
        traj = self._stored_trajectory(i)
        if not full:
            return traj
        fresh = resimulate(self.model(), traj)
        diff, where = compare_trajectories(traj, fresh)
        if not diff <= tolerance:
            raise RecordingError(f"{self.path}: episode {i}: the re-simulation differs from "
                                 f"the recording by {diff:.3g} in {where} (tolerance "
                                 f"{tolerance:g}{precision_note(traj)}): different "
                                 "simulator, settings or a damaged recording")
        return fresh

    def _stored_trajectory(self, i: int) -> Trajectory:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: episode {i} out of range (0..{n - 1})")
        i %= n
        msgs = self.messages(i)
        data = [d for topic, _, d in msgs if topic == TOPIC_TRAJECTORY]
        try:
            if len(data) != 1:
                raise ValueError(f"{len(data)} trajectory messages")
            traj = decode_trajectory(data[0])
            header = trajectory_header(data[0])[0]
            if header["version"] == 4 and header["muscles"] == "viewing":
                t0 = self._refs[i].log_time
                _fill_muscles(traj, [(t - t0, d) for topic, t, d in msgs if topic == TOPIC_STATE])
        except _ERRORS as exc:
            raise RecordingError(f"{self.path}: episode {i}: damaged trajectory ({exc})"
                                 ) from None
        return traj


def _fill_muscles(traj: Trajectory, state: list[tuple[int, bytes]]) -> None:
    """The muscle arrays of a format-4 "viewing" trajectory from its 100 Hz /arm26/state
    messages (time since the episode's start [ns], JSON)."""
    k = int(traj.meta["muscle_every"])
    rows = traj.act.shape[0]
    pos = np.array([t for t, _ in state], dtype=np.float64) / (float(traj.sample_dt) * 1e9 * k)
    r = np.rint(pos).astype(np.int64)
    keep = np.flatnonzero((np.abs(pos - r) < 1e-6) & (r >= 0) & (r < rows))
    values = json.loads(b"[" + b",".join(state[j][1] for j in keep) + b"]")
    for name, precision in traj.meta["muscle_precision"].items():
        if precision is not None and values:
            block = np.array([[v[name][m] for m in traj.muscle_names] for v in values])
            getattr(traj, name)[r[keep]] = block


def read_run(path: str | Path, *, validate: bool = False) -> Run:
    """Open a run file: metadata, model and every episode summary (trajectories on demand).

    A file cut short (a killed run) is read up to its last complete episode with a
    RuntimeWarning; ``run.complete`` is then False. RecordingError for a file that is not an
    intact arm26 run file (its message names the file, and the episode where one is damaged);
    FileNotFoundError for no such file.
    ``validate=True`` also decodes every trajectory now.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"run file not found: {path}")
    run = Run(path, _index_file(path))
    if not run.complete:
        dropped = " and an unfinished episode" if run._tail else ""
        warnings.warn(f"{path}: incomplete run file ({run._index.note or 'no summary section'}"
                      f"); read its {len(run)} complete episode(s){dropped}", RuntimeWarning,
                      stacklevel=2)
    if validate:
        run.validate()
    return run
