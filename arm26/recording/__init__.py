"""One MCAP file per optimisation run (format ``arm26.run/4``; docs/recording.md).

The package, one concern per module:

* ``writer``: :class:`RunWriter`, on ``mcap.writer.Writer`` (three chunks per episode, each
  finished with the writer's ``flush()``: a kill loses at most the episode in flight);
* ``reader``: :func:`read_run` and :class:`Run`, on ``mcap.reader`` (plus a record walk for
  files cut short);
* ``codec``: a Trajectory to the ``/arm26/trajectory`` message and back, exactly (pcodec);
* ``predict``: the reproducible predictions of hand, hand_vel and tau the codec subtracts;
* ``viewing``: the Foxglove channels ``/arm26/state``, ``/tf``, ``/arm26/scene``;
* ``schemas``: every channel's schema (Foxglove's published ones vendored in ``foxglove/``);
* ``resume``: continuing an interrupted run; ``verify``: re-simulation checks;
* ``live``: streaming to a running Foxglove app (optional, ``arm26[live]``);
* ``common``: names, constants, the error type, JSON conventions.
"""

from .codec import decode_trajectory, encode_trajectory
from .common import (
    EPISODE_GAP,
    FORMAT,
    FULL_RATE_FIELDS,
    MUSCLE_FIELDS,
    MUSCLE_SERIES,
    TOPIC_EPISODE,
    TOPIC_RUN,
    TOPIC_SCENE,
    TOPIC_STATE,
    TOPIC_TF,
    TOPIC_TRAJECTORY,
    VIEW_PRECISION,
    VIEW_RATE,
    RecordingError,
    _dumps,
    _plain,
    _unplain,
    environment,
    muscle_every,
    muscle_time,
)
from .reader import Run, read_run
from .verify import (
    VERIFY_TOLERANCE,
    array_differences,
    compare_trajectories,
    resimulate,
    simulation_settings,
)
from .writer import SYNC_INTERVAL, RunWriter

__all__ = ["RecordingError", "RunWriter", "Run", "read_run", "encode_trajectory",
           "decode_trajectory", "muscle_time", "muscle_every", "resimulate",
           "compare_trajectories", "array_differences", "simulation_settings", "environment",
           "FORMAT", "EPISODE_GAP", "VIEW_RATE", "VIEW_PRECISION", "FULL_RATE_FIELDS",
           "MUSCLE_FIELDS", "MUSCLE_SERIES", "VERIFY_TOLERANCE", "SYNC_INTERVAL", "TOPIC_RUN",
           "TOPIC_EPISODE", "TOPIC_TRAJECTORY", "TOPIC_SCENE", "TOPIC_STATE", "TOPIC_TF",
           "_dumps", "_plain", "_unplain"]
