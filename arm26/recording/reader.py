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

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata
from mcap.stream_reader import breakup_chunk

from ..model import ArmModel, load_model_from_string
from ..trajectory import Trajectory
from .codec import decode_trajectory
from .common import (
    FORMAT,
    MODEL_ATTACHMENT,
    TOPIC_EPISODE,
    TOPIC_RUN,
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
class _Index:
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: dict[str, bytes] = field(default_factory=dict)
    #: (offset of the chunk record, the topics of its messages)
    chunks: list[tuple[int, set[str]]] = field(default_factory=list)
    complete: bool = False
    note: str = ""                       # why the file is not complete


def _chunk_messages(f, offset: int, channels: dict[int, Channel]) -> list[tuple[str, int, bytes]]:
    """(topic, log time, data) of the messages of the chunk at ``offset`` (its Channel records
    go into ``channels``), by mcap's parser with the CRC checked; the record's lengths must
    agree (mcap's parser does not check them, and zstd ignores what follows a frame)."""
    f.seek(offset)
    op, length = struct.unpack("<BQ", f.read(9))
    stream = ReadDataStream(io.BytesIO(f.read(length) if op == Opcode.CHUNK and
                                       length < 1 << 40 else b""))
    chunk = Chunk.read(stream)
    if stream.count != length or not chunk.uncompressed_crc:
        raise McapError(f"damaged chunk record at byte {offset}")
    records = breakup_chunk(chunk, validate_crc=True)
    channels.update((r.id, r) for r in records if isinstance(r, Channel))
    return [(channels[r.channel_id].topic, r.log_time, r.data) for r in records
            if isinstance(r, Message)]


def _from_summary(f, size: int) -> _Index | None:
    """The index of a closed file with an intact summary section, else None."""
    if size < 8 + 9 + 20 + 8:
        return None
    f.seek(size - 8 - 29)
    op, _, summary_start, _, crc = struct.unpack("<BQQQI", f.read(29))
    if op != Opcode.FOOTER or not 8 <= summary_start < size:
        return None
    f.seek(summary_start)
    if crc and zlib.crc32(f.read(size - 12 - summary_start)) != crc:
        return None
    f.seek(0)
    reader = SeekingReader(f)
    summary = reader.get_summary()
    return summary and _Index(
        dict(summary.channels), list(reader.iter_metadata()),
        {a.name: a.data for a in reader.iter_attachments()},
        [(c.chunk_start_offset, {summary.channels[i].topic for i in c.message_index_offsets})
         for c in summary.chunk_indexes],
        complete=True)


def _scan(f, size: int) -> _Index:
    """Index a file by walking its records, up to the first one cut short."""
    idx, pos = _Index(), 8
    while True:
        f.seek(pos)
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
            idx.chunks.append((pos, set()))
        elif op == Opcode.MESSAGE_INDEX and idx.chunks:
            idx.chunks[-1][1].add(struct.unpack("<H", f.read(2))[0])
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
    for k, (offset, ids) in enumerate(idx.chunks):
        # the channels are in the first chunk(s); a chunk cut off before its message indexes
        # is read for its topics
        read = set() if idx.channels and ids else {
            t for t, _, _ in _chunk_messages(f, offset, idx.channels)}
        idx.chunks[k] = (offset, read | {idx.channels[c].topic for c in ids if c in idx.channels})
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
        self.path, self._index, self.complete = path, index, index.complete
        self.metadata = meta = {m.name: dict(m.metadata) for m in index.metadata
                                if m.name != "arm26.resume"}
        self.resumes = [dict(m.metadata) for m in index.metadata if m.name == "arm26.resume"]
        if "arm26.config" not in meta:
            raise RecordingError(f"{path}: no arm26 run configuration (arm26.config metadata) "
                                 "found: not an arm26 run file, or cut short inside its "
                                 "header")
        self.format = meta["arm26.config"].get("format", "")
        if self.format != FORMAT:
            raise RecordingError(
                f"{path}: file format {self.format or 'unknown'!r}; this version of arm26 "
                f"reads {FORMAT} only. Re-run the experiment to record it again, or read the "
                "file with the arm26 release that wrote it (format arm26.run/4: arm26 up to "
                "git commit 16f6213; arm26.run/3: the recorder kept in "
                "tools/recording_v3_baseline.py)")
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
        self.episodes: list[dict] = []
        #: per episode, its chunks (offset, topics): trajectory, viewing, summary
        self._chunks: list[list[tuple[int, set[str]]]] = []
        self._read_summaries()

    def _read_summaries(self) -> None:
        """The summary of every episode whose summary chunk is in the file; /arm26/run against
        the configuration metadata (MCAP metadata has no CRC, a chunk has)."""
        pending: list[tuple[int, set[str]]] = []
        with open(self.path, "rb") as f:
            for chunk in self._index.chunks:
                topics = chunk[1]
                if TOPIC_EPISODE not in topics and topics != {TOPIC_RUN}:
                    pending.append(chunk)
                    continue
                what = "damaged /arm26/run message" if TOPIC_RUN in topics else \
                    f"episode {len(self)}: damaged summary"
                try:
                    value = message_value(_chunk_messages(f, chunk[0], self._index.channels
                                                          )[0][2])
                    if TOPIC_EPISODE in topics and value.get("index") != len(self):
                        raise ValueError(f"summary of episode {value.get('index')!r}")
                except _ERRORS as exc:
                    raise RecordingError(f"{self.path}: {what} ({exc or 'no message'})"
                                         ) from None
                if TOPIC_EPISODE in topics:
                    self.episodes.append(value)
                    self._chunks.append([*pending, chunk])
                    pending = []
                elif value.get("config_json") != self.metadata["arm26.config"]["config"]:
                    raise RecordingError(f"{self.path}: corrupted: the arm26.config metadata "
                                         "differs from the configuration in /arm26/run")
        self._tail = len(pending)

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

    def chunks(self, i: int, topic: str | None = None) -> list[list[tuple[str, int, bytes]]]:
        """Per chunk of episode ``i`` (the trajectory, the viewing channels, the summary; only
        those holding ``topic`` if given), the (topic, log time, data) of its messages."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.path}: episode {i} out of range (0..{len(self) - 1})")
        try:
            with open(self.path, "rb") as f:
                return [_chunk_messages(f, offset, self._index.channels)
                        for offset, topics in self._chunks[i] if topic in (None, *topics)]
        except _ERRORS as exc:
            raise RecordingError(f"{self.path}: episode {i % len(self)}: damaged ({exc})"
                                 ) from None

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
        data = [d for c in self.chunks(i, TOPIC_TRAJECTORY) for topic, _, d in c
                if topic == TOPIC_TRAJECTORY]
        try:
            if len(data) != 1:
                raise ValueError(f"{len(data)} trajectory messages")
            traj = decode_trajectory(data[0])
        except _ERRORS as exc:
            raise RecordingError(f"{self.path}: episode {i % len(self)}: damaged trajectory "
                                 f"({exc})") from None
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
