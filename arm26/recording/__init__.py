"""One MCAP file per optimisation run (format ``arm26.run/5``; docs/recording.md), one concern
per module: ``writer`` (RunWriter, on mcap's Writer; resume), ``reader`` (read_run, Run),
``codec`` (the lossless trajectory message) with ``predict`` (the predictions it subtracts),
``viewing`` (the Foxglove channels), ``schemas``, ``verify`` (re-simulation checks), ``live``
(streaming to Foxglove, optional), ``common`` (names, constants, the error, JSON).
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
           "TOPIC_EPISODE", "TOPIC_TRAJECTORY", "TOPIC_SCENE", "TOPIC_STATE", "TOPIC_TF"]
