"""Resume: reopen a run file (interrupted or finished) to append episodes.

The complete episodes are copied message by message, byte for byte and in the same chunks,
into a fresh ``<path>.tmp``, which then atomically replaces the original (untouched until
then); an unfinished trailing episode is dropped; an ``arm26.resume`` metadata record notes
the resume. Writing continues with ``write_episode(writer.n_episodes, ...)``.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ..model import ArmModel
from .common import TOPIC_EPISODE, TOPIC_TRAJECTORY, _dumps, _plain, environment
from .reader import read_run


def resume(cls, path: str | Path, *, config: Mapping[str, Any] | None = None,
           model: ArmModel | None = None, fsync: bool = True, sync_interval: float = 1.0,
           config_update: Mapping[str, Any] | None = None, muscle_series: str | None = None):
    """A ``cls`` (RunWriter) continuing the run file at ``path``.

    ``config``, ``model``, ``muscle_series``: if given, must equal the recorded ones
    (ValueError otherwise). ``config_update``: keys of the configuration this resume changes
    (an experiment's larger budget); the ``arm26.resume`` record keeps the old values.
    ``writer.episodes`` holds the kept summaries, with the exact float64 ``u`` and
    ``J_total`` the optimiser was told.
    """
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
    if muscle_series is not None and muscle_series != run.muscle_series:
        raise ValueError(f"{path}: muscle_series {muscle_series!r} differs from the recorded "
                         f"{run.muscle_series!r}")
    new_config, changed = dict(run.config), {}
    if config_update:
        update = json.loads(_dumps(dict(config_update)))
        changed = {k: run.config.get(k) for k, v in update.items() if run.config.get(k) != v}
        new_config.update(update)
    writer = cls.__new__(cls)
    writer._setup(path, new_config, recorded, fsync, run.muscle_series, sync_interval)
    now = environment()
    record = {**({"config_was": _dumps(changed)} if changed else {}),
              "resumed_utc": now["created_utc"], "kept_episodes": str(len(run)),
              "was_complete": "true" if run.complete else "false",
              "dropped": "; ".join(dropped), "environment": _dumps(now)}
    if dropped:
        warnings.warn(f"{path}: resuming an interrupted run after its {len(run)} complete "
                      f"episode(s)", RuntimeWarning, stacklevel=3)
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
