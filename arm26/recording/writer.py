"""RunWriter: one optimisation run to one MCAP file, on ``mcap.writer.Writer``.

Per episode three chunks, each finished by the Writer's ``flush()`` (which also flushes the
file): the trajectory, the viewing channels, last the summary. An episode counts as recorded
once its summary chunk is in the file, so a kill of the process at any moment loses at most
the episode being written. The file is ``fdatasync``-ed in a background thread at most every
``sync_interval`` seconds (power-loss safety).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
import warnings
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import mcap.writer

from ..model import ArmModel
from ..trajectory import Trajectory
from . import live, predict, schemas
from .codec import VERSION, encode_trajectory
from .common import (
    FORMAT,
    GAP_NS,
    MODEL_ATTACHMENT,
    MUSCLE_RATE,
    TF_EVERY,
    TOPIC_EPISODE,
    TOPIC_RUN,
    TOPIC_TRAJECTORY,
    VIEW_RATE,
    _dumps,
    _plain,
    check_muscle_series,
    environment,
    message_json,
    message_value,
)
from .viewing import Viewer

#: Seconds between the background fdatasyncs (RunWriter's ``sync_interval``).
SYNC_INTERVAL = 1.0
_fdatasync = getattr(os, "fdatasync", os.fsync)
_monotonic = time.monotonic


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
        self._open(path, config, model, fsync, muscle_series, sync_interval, environment(), [])
        self._commit()

    def _open(self, path: Path, config: dict, model: ArmModel, fsync: bool, muscle_series: str,
              sync_interval: float, env: dict[str, str], resumes: list[dict]) -> None:
        """Start ``<path>.tmp``: header, metadata, model, schemas, channels, /arm26/run."""
        from .. import __version__

        if not float(sync_interval) >= 0:
            raise ValueError(f"sync_interval must be >= 0 seconds, got {sync_interval!r}")
        check_muscle_series(muscle_series)
        self.path, self.config, self.model = path, config, model
        self.muscle_series, self.episodes = muscle_series, []
        self._fsync, self.sync_interval, self._last_sync = fsync, float(sync_interval), -math.inf
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="arm26-recording")
        self._pending: Future | None = None
        self._t_next_ns, self._best, self._closed = 0, (math.inf, -1), False
        self._viewer, self._consts = Viewer(model), predict.constants(model)
        self._tmp = path.with_name(path.name + ".tmp")
        self._file = open(self._tmp, "wb")  # noqa: SIM115 (kept open for the run)
        w = self._mcap = mcap.writer.Writer(self._file, chunk_size=1 << 62)
        w.start(profile="", library=f"arm26/{__version__} mcap-python")
        w.add_metadata("arm26.config", {
            "format": FORMAT, "config": _dumps(config),
            **{str(k): v if isinstance(v, str) else _dumps(v) for k, v in config.items()
               if str(k) not in ("format", "config")}})
        w.add_metadata("arm26.environment", dict(env))
        names = {"muscle_names": list(model.muscle_names), "joint_names": list(model.joint_names)}
        model_meta = {"sha256": model.sha256, "attachment": MODEL_ATTACHMENT,
                      **{k: _dumps(v) for k, v in names.items()},
                      "timestep": repr(model.timestep)}
        w.add_metadata("arm26.model", model_meta)
        w.add_metadata("arm26.recording", {
            "muscle_series": muscle_series, "trajectory_version": str(VERSION),
            "muscle_rate": repr(MUSCLE_RATE), "view_rate": repr(VIEW_RATE),
            "tf_every": str(TF_EVERY)})
        for r in resumes:
            w.add_metadata("arm26.resume", r)
        w.add_attachment(0, 0, MODEL_ATTACHMENT, "application/xml", model.xml.encode())
        self._chan, channels = {}, schemas.channels(model)
        for topic, (name, encoding, schema, message_encoding) in channels.items():
            sid = w.register_schema(name, encoding, schemas.schema_bytes(schema))
            self._chan[topic] = w.register_channel(topic, message_encoding, sid)
        run_msg = message_json({"format": FORMAT, "config": config, "config_json": _dumps(config),
                                "environment": env, "model": {**model_meta, **names}},
                               schemas.RUN_SCHEMA)
        self._live = live.SINK
        if self._live:
            self._live.start(channels)
        self._write_chunks([[(TOPIC_RUN, 0, run_msg)]], 0)

    def _commit(self) -> None:
        """Atomically move the fresh file to its final name (the handle stays valid)."""
        self._sync(force=True)
        os.replace(self._tmp, self.path)
        with contextlib.suppress(OSError):      # platforms without directory fds
            fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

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
        """``summary`` with what :meth:`write_episode` fills in."""
        if "J_total" not in summary:
            raise ValueError("summary must hold 'J_total'")
        J, (best, best_i) = float(summary["J_total"]), self._best
        if J < best:                          # NaN never becomes the best
            best, best_i = J, index
        s = {**summary, "index": index}
        for k, v in {"u": [float(x) for x in traj.u], "status": traj.status,
                     "settle_time": None if traj.settle_time is None else float(traj.settle_time),
                     **({"endpoint": [float(x) for x in traj.endpoint]} if traj.n else {}),
                     "best_so_far": best if best_i >= 0 else J,
                     "best_index": best_i if best_i >= 0 else index,
                     "is_best": best_i == index}.items():
            s.setdefault(k, v)
        if s["settle_time"] is None:
            del s["settle_time"]
        return {**s, "t_start_ns": self._t_next_ns, "t_start": self._t_next_ns / 1e9,
                "duration": float(traj.t[-1]) if traj.n else 0.0, "n_samples": traj.n}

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
        summary_bytes = message_json(self._complete_summary(index, traj, summary),
                                     schemas.EPISODE_SCHEMA)
        t0 = self._t_next_ns
        data = encode_trajectory(traj, index, self._consts, muscle_series=self.muscle_series)
        viewing = self._viewer.messages(traj, index, t0)
        self._wait_sync()
        self._write_chunks([[(TOPIC_TRAJECTORY, t0, data)], viewing,
                            [(TOPIC_EPISODE, t0, summary_bytes)]], index)
        if self._fsync and _monotonic() - self._last_sync >= self.sync_interval:
            self._last_sync = _monotonic()
            self._pending = self._pool.submit(_fdatasync, self._file.fileno())
        self._after_episode(message_value(summary_bytes))
        return self.episodes[-1]

    def _write_chunks(self, chunks: list[list[tuple[str, int, bytes]]], sequence: int) -> None:
        """Each list of (topic, log time, data) as one chunk, flushed (and streamed live)."""
        for chunk in chunks:
            for topic, t, data in chunk:
                self._mcap.add_message(self._chan[topic], t, data, t, sequence)
            self._mcap.flush()
        if self._live:
            self._live.log([m for c in chunks for m in c])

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

        The complete episodes are copied, message by message and in the same chunks, into a
        fresh file that then replaces the original (untouched until then). ``config``,
        ``model``, ``muscle_series``: if given, must equal the recorded ones (ValueError
        otherwise). ``config_update``: keys of the configuration this resume changes (an
        experiment's larger budget); the ``arm26.resume`` record notes the resume and keeps
        the old values. ``writer.episodes`` holds the kept summaries, with the exact float64
        ``u`` and ``J_total`` the optimiser was told.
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
        now = environment()
        record = {**({"config_was": _dumps(changed)} if changed else {}),
                  "resumed_utc": now["created_utc"], "kept_episodes": str(len(run)),
                  "was_complete": "true" if run.complete else "false",
                  "dropped": "; ".join(dropped), "environment": _dumps(now)}
        if dropped:
            warnings.warn(f"{path}: resuming an interrupted run after its {len(run)} complete "
                          f"episode(s)", RuntimeWarning, stacklevel=2)
        writer = cls.__new__(cls)
        writer._open(path, {**run.config, **update}, recorded, fsync, run.muscle_series,
                     sync_interval, run.environment, [*run.resumes, record])
        for i, summary in enumerate(run.episodes):
            writer._write_chunks(run.chunks(i), i)
            writer._after_episode(summary)
        writer._commit()
        return writer
