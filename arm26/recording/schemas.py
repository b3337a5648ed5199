"""The schemas of a run file's channels (docs/recording.md).

``foxglove.SceneUpdate`` and ``foxglove.FrameTransforms`` are Foxglove's published JSON schemas,
vendored verbatim in ``foxglove/`` (source and version in its README). The arm26 JSON schemas
stay within what Foxglove's JSON-schema parser accepts: every object lists its properties, every
property has one plain type (no ``anyOf``), numbers are numbers. Values a JavaScript viewer
cannot hold (non-finite floats, integers beyond 2^53) are listed in a message's ``literals``
instead (``common.message_json``).

The episode and run fields are tables below: adding a typed field is one line there. Fields a
table does not list are still recorded as given (``additionalProperties``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from functools import cache
from pathlib import Path

from .common import (
    TOPIC_EPISODE,
    TOPIC_RUN,
    TOPIC_SCENE,
    TOPIC_STATE,
    TOPIC_TF,
    TOPIC_TRAJECTORY,
    TRAJECTORY_ENCODING,
)

_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_LITERALS = ("string[]", "values left out for JavaScript viewers, each '<JSON pointer> <JSON "
                         "text>': non-finite floats, integers beyond 2^53 (the reader restores "
                         "them)")
#: /arm26/episode, one message per episode: field -> (type, description). Types: "number",
#: "integer", "string", "boolean", "T[]" (array of T), a dict of fields (an object) or
#: [a dict of fields] (an array of objects).
EPISODE_FIELDS: dict = {
    "index": ("integer", "episode number, from 0"),
    "u": ("number[]", "held muscle stimulation, MJCF tendon order (exact float64)"),
    "J_total": ("number", "the run's objective (exact float64): eq. 7 in the penalty mode, "
                          "J_opt in the task mode"),
    "y": ("number", "the value told to the optimiser (task mode: log J_opt); absent: +inf"),
    "J_eq7": ("number", "task mode: eq. 7's J_total of the episode, for comparison"),
    "J_opt": ("number", "the optimality cost"),
    "J_raw": ("number", "the cost before a penalty replaced it"),
    "penalised": ("boolean", "J_total is the penalty, not the cost"),
    "costs": ({"J_total": ("number", ""), "J_opt": ("number", ""), "task": ("number", "")},
              "every cost term by name"),
    "cost_error": ("string", "why the cost could not be computed"),
    "status": ("string", "trajectory status ('ok', 'not_settled', 'failed:...')"),
    "settle_time": ("number", "time the hand came to rest [s]; absent if it did not"),
    "endpoint": ("number[]", "hand (x, z) at the last sample [m]"),
    "rest_gap": ("number", "distance from the last sample's hand to the rest posture [m]"),
    "rest_x": ("number", "rest posture's hand x [m]"),
    "rest_z": ("number", "rest posture's hand z [m]"),
    "rest_q": ("number[]", "rest posture (shoulder, elbow) [rad]"),
    "rest_ok": ("boolean", "the rest posture is converged, physical and stable"),
    "rest_limit": ("integer[]", "per joint -1 / +1: resting on its lower / upper limit"),
    "rest_miss": ("number", "task mode: the rest hand's miss (bar: x - x*; point: distance) [m]"),
    "miss": ("number", "the episode's own miss at its last sample (bar: x - x*; point: "
                       "distance) [m]"),
    "feasible": ("boolean", "task mode: the rest posture meets the task within tol"),
    "missed": ("boolean", "task mode: the episode ended more than tol from its rest posture"),
    "best_so_far": ("number", "lowest J_total of episodes 0..index"),
    "best_index": ("integer", "episode holding best_so_far"),
    "is_best": ("boolean", "this episode set a new best"),
    "t_start": ("number", "start of the episode on the file's timeline [s]"),
    "t_start_ns": ("integer", "the same [ns]"),
    "duration": ("number", "last sample time [s]"),
    "n_samples": ("integer", "samples of the trajectory"),
    "opt": ({"group": ("integer", "ask the episode came from"),
             "pos": ("integer", "its position in the ask"), "size": ("integer", "ask size")},
            "optimiser bookkeeping (its state: a resume rebuilds the optimiser from it)"),
    "timing": ({"simulate": ("number", "this episode's simulation [s]"),
                "batch": ("integer", "episodes of its ask"),
                "ask": ("number", "[s]")}, "where the episode's time went"),
    "literals": _LITERALS,
}
EPISODE_REQUIRED = ("index", "u", "status", "best_index", "is_best", "t_start", "duration",
                    "n_samples")
#: The configuration's typed fields, in /arm26/run (metadata arm26.config holds it exactly).
CONFIG_FIELDS: dict = {
    "cost": ("string", "cost key (arm26.costs)"),
    "optimizer": ("string", "optimiser name"),
    "seed": ("integer", "random seed"),
    "iters": ("integer", "optimiser iterations"),
    "n_init": ("integer", "initial design points"),
    "budget": ("integer", "episodes"),
    "duration": ("number", "fixed episode duration [s]; absent: free"),
    "constraint": ({"mode": ("string", "'task' (a constraint on the rest posture) or "
                                       "'penalty' (eq. 7)"),
                    "tol": ("number", "task mode: tolerance on the rest hand [m]"),
                    "pool": ("integer", "task mode: feasible points of BO's pool"),
                    "objective": ("string", "what the run minimises"),
                    "told": ("string", "what the optimiser is told"),
                    "missed": ("string", "what a missed episode gets")},
                   "how the task enters the run"),
    "j_total": ("string", "how J_total is formed"),
    "model_sha256": ("string", "SHA-256 of the MJCF"),
    "literals": _LITERALS,
}
RUN_FIELDS: dict = {
    "format": ("string", "file format (arm26.run/5)"),
    "config": (CONFIG_FIELDS, "the run configuration (exactly: metadata arm26.config)"),
    "config_json": ("string", "the whole configuration as JSON text"),
    "environment": ({k: ("string", "") for k in (
        "arm26_version", "mujoco_version", "numpy_version", "scipy_version", "mcap_version",
        "pcodec_version", "python_version", "platform", "created_utc", "git_commit",
        "git_dirty")}, "versions and provenance"),
    "model": ({"sha256": ("string", "SHA-256 of the MJCF"),
               "attachment": ("string", "the attachment holding it"),
               "muscle_names": ("string[]", ""), "joint_names": ("string[]", "")},
              "the model's identity"),
}


def _schema(spec, description: str = "") -> dict:
    if isinstance(spec, dict):
        out = {"type": "object",
               "properties": {k: _schema(*v) for k, v in spec.items()},
               "additionalProperties": True}
    elif isinstance(spec, list):                     # [fields]: an array of objects
        out = {"type": "array", "items": _schema(spec[0])}
    elif spec.endswith("[]"):
        out = {"type": "array", "items": {"type": spec[:-2]}}
    else:
        out = {"type": spec}
    return {**out, "description": description} if description else out


def _top(title: str, fields: dict, required: Sequence[str] = (), description: str = "") -> dict:
    return {"$schema": _DRAFT, "title": title, **_schema(fields, description),
            "required": list(required)}


EPISODE_SCHEMA = _top("arm26.EpisodeSummary", EPISODE_FIELDS, EPISODE_REQUIRED,
                      "One optimisation episode: the stimulation tried, its costs and outcome")
RUN_SCHEMA = _top("arm26.Run", RUN_FIELDS, ("format", "config_json", "environment", "model"),
                  "The run: configuration, environment and model identity")


def state_schema(joint_names: Sequence[str], muscle_names: Sequence[str]) -> dict:
    """``/arm26/state`` (50 Hz): the arm and its muscles at one sample, every value a number
    at a fixed path named after the model's joints and muscles (``q.elbow``, ``f_mtu.SAV``)."""
    def named(names, unit, what):
        return ({n: ("number", f"{what} of {n} [{unit}]") for n in names}, f"{what} [{unit}]")

    fields = {"episode": ("integer", "episode number"),
              "t": ("number", "time since the episode's start [s]"),
              "q": named(joint_names, "rad", "joint angle"),
              "qd": named(joint_names, "rad/s", "joint velocity"),
              "tau": named(joint_names, "N m", "net muscle torque"),
              "hand": ({"x": ("number", "hand x (forward) [m]"), "z": ("number", "hand z (up) [m]"),
                        "speed": ("number", "tangential hand speed [m/s]")}, "hand site"),
              "u": named(muscle_names, "1", "stimulation"),
              "gamma": named(muscle_names, "1", "Ca2+ concentration gamma"),
              "act": named(muscle_names, "1", "activity a"),
              "l_ce": named(muscle_names, "m", "contractile element length"),
              "f_mtu": named(muscle_names, "N", "muscle-tendon force")}
    return _top("arm26.State", fields, list(fields))


@cache
def foxglove_schema(name: str) -> dict:
    """A Foxglove schema as published ("SceneUpdate", "FrameTransforms")."""
    return json.loads((Path(__file__).parent / "foxglove" / f"{name}.json").read_text())


#: The JSON header of a trajectory message (codec.py); Python reads it, not Foxglove.
TRAJECTORY_FIELDS: dict = {
    "version": ("integer", "5"), "index": ("integer", "episode"), "n": ("integer", "samples"),
    "time": ("string", "'implicit' (t = i sample_dt, not stored) or 'column'"),
    "muscle_every": ("integer", "row step of the muscle arrays"), "muscle_rows": ("integer", ""),
    "muscles": ("string", "muscle_series: 'viewing' or 'exact'"),
    "muscle_precision": ("object", "per muscle array its largest rounding error (null: not "
                                   "stored)"),
    "columns": ([{"name": ("string", ""), "dtype": ("string", ""), "shape": ("integer[]", ""),
                  "codec": ("string", "'pcodec' or 'raw'"), "sizes": ("integer[]", "of its blobs"),
                  "predictor": ("string", "hand, hand_vel, tau (from q, qd, qdd) or integral"),
                  "of": ("string", "the derivative an integral prediction integrates"),
                  "decimals": ("integer", "stored as round(x 10^decimals)")}],
                "the stored arrays, in the order of their bytes"),
    "fields": ("object", "the other fields of the Trajectory"), "tuple_fields": ("string[]", ""),
    "predict": ("object", "predict.constants of the model (absent: no predictions)"),
    "crc32": ("integer", "CRC-32 of the decoded arrays' bytes"),
}
TRAJECTORY_HEADER_SCHEMA = _top(
    "arm26.TrajectoryHeader", TRAJECTORY_FIELDS, [k for k in TRAJECTORY_FIELDS if k != "predict"],
    "magic 'ARM26TRJ', uint32 LE header length, this JSON, then the columns' bytes")


def schema_bytes(schema: dict) -> bytes:
    """A schema as the compact UTF-8 JSON stored in the MCAP schema record."""
    return json.dumps(schema, separators=(",", ":")).encode()


def channels(model) -> dict[str, tuple[str, str, dict, str]]:
    """topic -> (schema name, schema encoding, schema, message encoding) of a run file."""
    state = state_schema(model.joint_names, model.muscle_names)
    return {
        TOPIC_RUN: ("arm26.Run", "jsonschema", RUN_SCHEMA, "json"),
        TOPIC_EPISODE: ("arm26.EpisodeSummary", "jsonschema", EPISODE_SCHEMA, "json"),
        TOPIC_SCENE: ("foxglove.SceneUpdate", "jsonschema",
                      foxglove_schema("SceneUpdate"), "json"),
        TOPIC_STATE: ("arm26.State", "jsonschema", state, "json"),
        TOPIC_TF: ("foxglove.FrameTransforms", "jsonschema",
                   foxglove_schema("FrameTransforms"), "json"),
        TOPIC_TRAJECTORY: ("arm26.TrajectoryColumns", TRAJECTORY_ENCODING,
                           TRAJECTORY_HEADER_SCHEMA, TRAJECTORY_ENCODING),
    }
