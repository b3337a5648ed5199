"""RunWriter: one optimisation run to one MCAP file, on ``mcap.writer.Writer``.

Per episode three chunks, each finished by the writer's ``flush()`` (which also flushes the
file): the trajectory (``/arm26/trajectory``), the viewing channels (``/arm26/scene``,
``/arm26/state``, ``/tf``) and last the summary (``/arm26/episode``). An episode counts as
recorded once its summary chunk is in the file, so a kill of the process at any moment loses
at most the episode being written. The file is ``fdatasync``-ed in a background thread at most
every ``sync_interval`` seconds (power-loss safety). :meth:`RunWriter.resume` continues a
file: its complete episodes are copied, message by message and in the same chunks, into a
fresh file that then replaces it.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import mcap.writer
import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.records import MessageIndex

from ..model import ArmModel
from ..trajectory import Trajectory
from . import live, predict, schemas
from .codec import VERSION, encode_trajectory
from .common import (
    FORMAT,
    GAP_NS,
    MODEL_ATTACHMENT,
    MUSCLE_RATE,
    MUSCLE_SERIES,
    TF_EVERY,
    TOPIC_EPISODE,
    TOPIC_RUN,
    TOPIC_SCENE,
    TOPIC_STATE,
    TOPIC_TF,
    TOPIC_TRAJECTORY,
    TRAJECTORY_ENCODING,
    VIEW_RATE,
    _dumps,
    _plain,
    environment,
    message_json,
    message_value,
)
from .viewing import Viewer

#: Seconds between the background fdatasyncs (RunWriter's ``sync_interval``).
SYNC_INTERVAL = 1.0
#: zstd level of the chunks: mcap 1.6 compresses at zstd's default, 3, and has no parameter
#: for it; level 1 takes half the time and on the viewing JSON is 17 % smaller.
ZSTD_LEVEL = 1
_fdatasync = getattr(os, "fdatasync", os.fsync)
_monotonic = time.monotonic
_RECORD = [("op", "u1"), ("length", "<u8"), ("channel", "<u2"), ("sequence", "<u4"),
           ("log", "<u8"), ("publish", "<u8")]


class _Zstd:
    """Stands in for the ``zstandard`` module in ``mcap.writer`` while :class:`_Writer`
    finishes a chunk (mcap 1.6 calls ``zstandard.compress(data)`` there). A compressor per
    call (8 us): they are not thread-safe; another thread's writer at the same moment gets
    either level, both plain zstd."""

    @staticmethod
    def compress(data: bytes) -> bytes:
        return zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(data)


class _Writer(mcap.writer.Writer):
    """``mcap.writer.Writer`` with chunks compressed at :data:`ZSTD_LEVEL` and
    :meth:`add_messages`, many messages on one channel in one call (~400 messages per episode
    through ``add_message`` cost ~4 ms, a third of the time budget for recording). This relies
    on mcap 1.6's private ``_Writer__chunk_builder`` and ``_Writer__statistics`` (pinned in
    pyproject.toml; the tests read the files back with ``mcap.reader`` and compare)."""

    def flush(self) -> None:
        mcap.writer.zstandard = _Zstd
        try:
            super().flush()
        finally:
            mcap.writer.zstandard = zstandard

    def add_messages(self, channel_id: int, times: Sequence[int], payloads, sequence: int = 0
                     ) -> None:
        """The records and index entries ``add_message`` would append to the chunk in
        progress; ``payloads``: a list of bytes, or the rows of an (n, L) uint8 array."""
        if not len(payloads):
            return
        times = np.asarray(times, dtype=np.int64)
        if not isinstance(payloads, np.ndarray):              # of one length (JsonRows)
            payloads = np.frombuffer(b"".join(payloads), np.uint8).reshape(len(times), -1)
        n, size = payloads.shape
        head = np.zeros(n, dtype=_RECORD)
        head["op"], head["length"], head["channel"] = Opcode.MESSAGE, 22 + size, channel_id
        head["sequence"], head["log"], head["publish"] = sequence, times, times
        records = np.empty((n, 31 + size), dtype=np.uint8)
        records[:, :31] = head.view(np.uint8).reshape(n, 31)
        records[:, 31:] = payloads
        builder, stats = self._Writer__chunk_builder, self._Writer__statistics
        offsets = builder.count + (31 + size) * np.arange(n, dtype=np.int64)
        builder.record_writer.write(records)
        lo, hi = int(times.min()), int(times.max())
        for rec, count in ((builder, builder.num_messages), (stats, stats.message_count)):
            rec.message_start_time = min(rec.message_start_time, lo) if count else lo
            rec.message_end_time = max(rec.message_end_time, hi)
        builder.num_messages += n
        builder.message_indices.setdefault(channel_id, _MessageIndex(channel_id, [])
                                           ).records.append(np.stack([times, offsets], axis=1))
        stats.channel_message_counts[channel_id] += n
        stats.message_count += n


class _MessageIndex(MessageIndex):
    """A MessageIndex whose records are (k, 2) arrays of (log time, offset), written in one
    piece (``MessageIndex.write`` packs entry by entry)."""

    def write(self, stream) -> None:
        entries = np.concatenate([np.reshape(r, (-1, 2)) for r in self.records]).astype("<u8")
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(entries.nbytes)
        stream.write(entries.tobytes())
        stream.finish_record()


class RunWriter:
    """Writes one optimisation run to an MCAP file (docs/recording.md)::

        with RunWriter("recordings/run.mcap", config, model) as rec:
            for k in range(budget):
                rec.write_episode(k, traj, {"u": list(u), "J_total": J, "costs": {...}})

    Args:
        path: the file to create (written as ``<path>.tmp``, renamed once its header,
            metadata, model and channels are on disk).
        config: the run configuration, a JSON-able dict, stored as given.
        model: the ArmModel simulated; its exact MJCF is attached with its SHA-256.
        overwrite: replace an existing file (default: FileExistsError).
        fsync, sync_interval: ``fdatasync`` in the background after an episode when the last
            sync is at least ``sync_interval`` s old (0: every episode), and at close.
        muscle_series: ``"viewing"`` (default): the per-muscle arrays gamma, act, l_ce, f_mtu
            at 100 Hz to :data:`VIEW_PRECISION`; ``"exact"``: all six exactly (float64).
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
            config = json.loads(_dumps(dict(config)))
        except TypeError as exc:
            raise TypeError(f"config is not JSON-serialisable: {exc}") from None
        self._setup(path, config, model, fsync, muscle_series, sync_interval)
        self._open(environment(), [])
        self._commit()

    def _setup(self, path: Path, config: dict, model: ArmModel, fsync: bool,
               muscle_series: str, sync_interval: float) -> None:
        if not float(sync_interval) >= 0:
            raise ValueError(f"sync_interval must be >= 0 seconds, got {sync_interval!r}")
        if muscle_series not in MUSCLE_SERIES:
            raise ValueError(f"muscle_series must be one of {MUSCLE_SERIES}, got "
                             f"{muscle_series!r}")
        self.path, self.config, self.model = path, config, model
        self.muscle_series = muscle_series
        self.episodes: list[dict] = []
        self._fsync, self.sync_interval = fsync, float(sync_interval)
        self._last_sync = -math.inf
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="arm26-recording")
        self._pending: Future | None = None
        self._t_next_ns = 0
        self._best = (math.inf, -1)
        self._closed = False
        self._viewer = Viewer(model)
        self._consts = predict.constants(model)
        self._live = live.SINK

    def _open(self, env: dict[str, str], resumes: list[dict]) -> None:
        """Start ``<path>.tmp``: header, metadata, model, schemas, channels, /arm26/run."""
        from .. import __version__

        self._tmp = self.path.with_name(self.path.name + ".tmp")
        self._file = open(self._tmp, "wb")  # noqa: SIM115 (kept open for the run)
        w = self._mcap = _Writer(self._file, chunk_size=1 << 62)
        w.start(profile="", library=f"arm26/{__version__} mcap-python")
        model = self.model
        w.add_metadata("arm26.config", {
            "format": FORMAT, "config": _dumps(self.config),
            **{str(k): v if isinstance(v, str) else _dumps(v) for k, v in self.config.items()
               if str(k) not in ("format", "config")}})
        w.add_metadata("arm26.environment", dict(env))
        model_meta = {"sha256": model.sha256, "attachment": MODEL_ATTACHMENT,
                      "muscle_names": _dumps(list(model.muscle_names)),
                      "joint_names": _dumps(list(model.joint_names)),
                      "timestep": repr(model.timestep)}
        w.add_metadata("arm26.model", model_meta)
        w.add_metadata("arm26.recording", {
            "muscle_series": self.muscle_series, "trajectory_version": str(VERSION),
            "muscle_rate": repr(MUSCLE_RATE), "view_rate": repr(VIEW_RATE),
            "tf_every": str(TF_EVERY)})
        for r in resumes:
            w.add_metadata("arm26.resume", r)
        w.add_attachment(0, 0, MODEL_ATTACHMENT, "application/xml", model.xml.encode())
        self._channels = channels(model)
        self._chan = {}
        for topic, (name, encoding, schema, message_encoding) in self._channels.items():
            sid = w.register_schema(name, encoding, schemas.schema_bytes(schema))
            self._chan[topic] = w.register_channel(topic, message_encoding, sid)
        run_msg = {"format": FORMAT, "config": self.config, "config_json": _dumps(self.config),
                   "environment": env,
                   "model": {**model_meta, "muscle_names": list(model.muscle_names),
                             "joint_names": list(model.joint_names)}}
        self._run_msg = message_json(run_msg, schemas.RUN_SCHEMA)
        w.add_message(self._chan[TOPIC_RUN], 0, self._run_msg, 0)
        w.flush()
        if self._live:
            self._live.start(self._channels, self._run_msg)

    def _commit(self) -> None:
        """Atomically move the fresh file to its final name (the handle stays valid)."""
        self._sync(force=True)
        os.replace(self._tmp, self.path)
        try:
            fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except OSError:  # pragma: no cover (platforms without directory fds)
            pass

    def _sync(self, force: bool = False) -> None:
        self._wait_sync()
        self._file.flush()
        if self._fsync or force:
            _fdatasync(self._file.fileno())

    def _wait_sync(self) -> None:
        if self._pending is not None:
            self._pending.result()
            self._pending = None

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
        if J < best:                          # NaN never becomes the best
            best, best_i = J, index
        s.setdefault("best_so_far", best if best_i >= 0 else J)
        s.setdefault("best_index", best_i if best_i >= 0 else index)
        s.setdefault("is_best", best_i == index)
        self._best = (best, best_i)
        s["t_start_ns"] = self._t_next_ns
        s["t_start"] = self._t_next_ns / 1e9
        s["duration"] = float(traj.t[-1]) if traj.n else 0.0
        s["n_samples"] = traj.n
        return s

    def write_episode(self, index: int, traj: Trajectory, summary: Mapping[str, Any]) -> dict:
        """Append one episode; returns the summary as recorded.

        ``summary``: ``J_total`` (required), ``u`` (the optimiser's x, exactly; default
        ``traj.u``), ``costs`` and any other JSON-able fields. ``status``, ``settle_time``,
        ``endpoint`` default to the trajectory's; ``best_so_far``, ``best_index``,
        ``is_best`` are filled in unless given; ``t_start``, ``t_start_ns``, ``duration``,
        ``n_samples`` are set here. On return the episode is flushed to the operating
        system: it survives a kill of the process.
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
            summary_bytes = message_json(s, schemas.EPISODE_SCHEMA)
        except (TypeError, ValueError):
            self._best = best_before
            raise
        t0 = self._t_next_ns
        data = encode_trajectory(traj, index, self._consts, muscle_series=self.muscle_series)
        times, state, tf_times, tf = self._viewer.messages(traj, index, t0)
        self._wait_sync()
        self._write_chunks([[(TOPIC_TRAJECTORY, [t0], [data])],
                            [(TOPIC_SCENE, [t0], [self._viewer.scene(t0)]),
                             (TOPIC_STATE, times, state), (TOPIC_TF, tf_times, tf)],
                            [(TOPIC_EPISODE, [t0], [summary_bytes])]], index)
        if self._fsync and _monotonic() - self._last_sync >= self.sync_interval:
            self._last_sync = _monotonic()
            self._pending = self._pool.submit(_fdatasync, self._file.fileno())
        self._after_episode(message_value(summary_bytes))
        return self.episodes[-1]

    def _write_chunks(self, groups: list, index: int) -> None:
        """Each group of (topic, times, payloads) as one chunk, flushed (and streamed)."""
        for group in groups:
            for topic, times, payloads in group:
                self._mcap.add_messages(self._chan[topic], times, payloads, index)
            self._mcap.flush()
        if self._live:
            self._live.log([m for g in groups for m in g])

    def _after_episode(self, s: dict) -> None:
        """Advance the writer past a recorded episode summary (write_episode, resume, bench)."""
        if float(s["J_total"]) < self._best[0]:
            self._best = (float(s["J_total"]), int(s["index"]))
        self.episodes.append(s)
        self._t_next_ns = int(s["t_start_ns"]) + int(round(float(s["duration"]) * 1e9)) + GAP_NS

    def close(self, status: str = "finished") -> None:
        """Write the MCAP summary section and footer and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._wait_sync()
            self._mcap.add_metadata("arm26.end", {"status": status,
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

    @classmethod
    def resume(cls, path: str | Path, *, config: Mapping[str, Any] | None = None,
               model: ArmModel | None = None, fsync: bool = True,
               sync_interval: float = SYNC_INTERVAL, muscle_series: str | None = None,
               config_update: Mapping[str, Any] | None = None) -> RunWriter:
        """Reopen a run file (interrupted or finished) to append episodes, from
        ``writer.n_episodes`` on; an unfinished last episode is dropped (with a warning).

        ``config``, ``model``, ``muscle_series``: if given, must equal the recorded ones
        (ValueError otherwise). ``config_update``: keys of the configuration this resume
        changes (an experiment's larger budget); the ``arm26.resume`` record notes the resume
        and keeps the old values. ``writer.episodes`` holds the kept summaries, with the exact
        float64 ``u`` and ``J_total`` the optimiser was told.
        """
        from .reader import read_run

        path = Path(path)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            run = read_run(path)
        dropped = [str(c.message) for c in caught if issubclass(c.category, RuntimeWarning)]
        if config is not None and _plain(dict(config)) != _plain(run.config):
            diff = sorted(k for k in set(config) | set(run.config)
                          if _plain(config.get(k)) != _plain(run.config.get(k)))
            raise ValueError(f"{path}: config differs from the recorded one in {diff}")
        recorded = run.model()
        if model is not None and model.sha256 != recorded.sha256:
            raise ValueError(f"{path}: model differs from the recorded one (SHA-256 "
                             f"{model.sha256[:12]} vs {recorded.sha256[:12]})")
        if muscle_series not in (None, run.muscle_series):
            raise ValueError(f"{path}: muscle_series {muscle_series!r} differs from the "
                             f"recorded {run.muscle_series!r}")
        update = json.loads(_dumps(dict(config_update or {})))
        changed = {k: run.config.get(k) for k, v in update.items() if run.config.get(k) != v}
        writer = cls.__new__(cls)
        writer._setup(path, {**run.config, **update}, recorded, fsync, run.muscle_series,
                      sync_interval)
        now = environment()
        record = {**({"config_was": _dumps(changed)} if changed else {}),
                  "resumed_utc": now["created_utc"], "kept_episodes": str(len(run)),
                  "was_complete": "true" if run.complete else "false",
                  "dropped": "; ".join(dropped), "environment": _dumps(now)}
        if dropped:
            warnings.warn(f"{path}: resuming an interrupted run after its {len(run)} complete "
                          f"episode(s)", RuntimeWarning, stacklevel=2)
        writer._open(run.environment, [*run.resumes, record])
        for i, summary in enumerate(run.episodes):
            chunks: list[dict[str, tuple[list, list]]] = [{}, {}, {}]
            for topic, t, data in run.messages(i):
                k = 0 if topic == TOPIC_TRAJECTORY else 2 if topic == TOPIC_EPISODE else 1
                times, payloads = chunks[k].setdefault(topic, ([], []))
                times.append(t)
                payloads.append(data)
            writer._write_chunks([[(topic, *tp) for topic, tp in c.items()] for c in chunks], i)
            writer._after_episode(summary)
        writer._commit()
        return writer


def channels(model: ArmModel) -> dict[str, tuple[str, str, dict, str]]:
    """topic -> (schema name, schema encoding, schema, message encoding) of a run file."""
    state = schemas.state_schema(model.joint_names, model.muscle_names)
    return {
        TOPIC_RUN: ("arm26.Run", "jsonschema", schemas.RUN_SCHEMA, "json"),
        TOPIC_EPISODE: ("arm26.EpisodeSummary", "jsonschema", schemas.EPISODE_SCHEMA, "json"),
        TOPIC_SCENE: ("foxglove.SceneUpdate", "jsonschema",
                      schemas.foxglove_schema("SceneUpdate"), "json"),
        TOPIC_STATE: ("arm26.State", "jsonschema", state, "json"),
        TOPIC_TF: ("foxglove.FrameTransforms", "jsonschema",
                   schemas.foxglove_schema("FrameTransforms"), "json"),
        TOPIC_TRAJECTORY: ("arm26.TrajectoryColumns", TRAJECTORY_ENCODING,
                           schemas.TRAJECTORY_HEADER_SCHEMA, TRAJECTORY_ENCODING),
    }
