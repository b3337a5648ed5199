"""JSON schemas of the messages in an arm26 run file (docs/recording.md).

Every JSON channel of a run file carries one of these schemas (MCAP schema encoding
``jsonschema``), so Foxglove can offer message paths and tests can validate messages with
``jsonschema``. The joint and muscle channels name their fields after the model's joints and
muscles (``q.shoulder``, ``f_mtu.SAV``), which is what Foxglove's Plot panel wants, so their
schemas are built per model by :func:`joints_schema` and :func:`muscles_schema`.

The two Foxglove schemas (``foxglove.FrameTransforms``, ``foxglove.SceneUpdate``) follow the
published definitions (github.com/foxglove/foxglove-sdk, schemas/jsonschema); the SceneUpdate
one is the subset of fields arm26 writes.

The trajectory channel is not JSON: its schema (:data:`TRAJECTORY_HEADER_SCHEMA`) describes
the JSON header that precedes the binary columns (see ``arm26.recording``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence

_DRAFT = "https://json-schema.org/draft/2020-12/schema"

#: A float that may be non-finite: JSON numbers, or the strings "NaN", "Infinity", "-Infinity"
#: (JSON has no literal for them; the reader turns these strings back into floats).
REAL = {"anyOf": [{"type": "number"},
                  {"type": "string", "enum": ["NaN", "Infinity", "-Infinity"]}]}

_NUMBER = {"type": "number"}


def _obj(props: dict, required: Sequence[str] | None = None, title: str | None = None,
         description: str | None = None, additional: bool = False) -> dict:
    out: dict = {}
    if title:
        out["title"] = title
    if description:
        out["description"] = description
    out["type"] = "object"
    out["properties"] = props
    out["required"] = list(props) if required is None else list(required)
    out["additionalProperties"] = additional
    return out


def _named(names: Sequence[str], unit: str, what: str) -> dict:
    return _obj({n: {"type": "number", "description": f"{what} of {n} [{unit}]"} for n in names},
                description=f"{what} [{unit}], by name")


# --------------------------------------------------------------------------- summary channel
#: Schema of one episode summary (topic ``/arm26/episode``), one message per episode.
SUMMARY_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "arm26.EpisodeSummary",
    "description": "One optimisation episode: the stimulation tried, its costs and outcome. "
                   "Fields beyond those listed may be added by the experiment (e.g. optimiser "
                   "diagnostics); they are kept as given.",
    "type": "object",
    "properties": {
        "index": {"type": "integer", "minimum": 0, "description": "episode number, from 0"},
        "u": {"type": "array", "items": REAL, "minItems": 1,
              "description": "held muscle stimulation, MJCF tendon order (exact float64)"},
        "J_total": {**REAL, "description": "task + weighted optimality cost (exact float64)"},
        "costs": {"type": "object", "additionalProperties": REAL,
                  "description": "every cost term by name"},
        "status": {"type": "string", "description": "Trajectory status ('ok', 'not_settled', "
                                                    "'failed:...')"},
        "settle_time": {**REAL, "description": "time the hand came to rest [s]; absent if it "
                                               "did not"},
        "endpoint": {"type": "array", "items": REAL, "minItems": 2, "maxItems": 2,
                     "description": "hand (x, z) at the last sample [m]"},
        "best_so_far": {**REAL, "description": "lowest J_total of episodes 0..index"},
        "best_index": {"type": "integer", "minimum": 0,
                       "description": "episode holding best_so_far"},
        "is_best": {"type": "boolean", "description": "this episode set a new best"},
        "t_start": {"type": "number", "minimum": 0,
                    "description": "start of the episode on the file's timeline [s]"},
        "duration": {"type": "number", "minimum": 0, "description": "last sample time [s]"},
        "n_samples": {"type": "integer", "minimum": 0},
    },
    "required": ["index", "u", "J_total", "status", "best_so_far", "best_index", "is_best",
                 "t_start", "duration", "n_samples"],
    "additionalProperties": True,
}

#: Schema of the run message (topic ``/arm26/run``, one message at time 0): the configuration,
#: the environment and the model identity, for viewers that do not show MCAP metadata.
RUN_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "arm26.Run",
    "type": "object",
    "properties": {
        "format": {"type": "string"},
        "config": {"type": "object"},
        "environment": {"type": "object"},
        "model": _obj({"sha256": {"type": "string"}, "attachment": {"type": "string"},
                       "muscle_names": {"type": "array", "items": {"type": "string"}},
                       "joint_names": {"type": "array", "items": {"type": "string"}}},
                      additional=True),
    },
    "required": ["format", "config", "environment", "model"],
    "additionalProperties": True,
}


# --------------------------------------------------------------------------- viewing channels
def state_schema(joint_names: Sequence[str], muscle_names: Sequence[str]) -> dict:
    """Schema of ``/arm26/state`` (100 Hz): the arm and its muscles at one sample.

    Plot-friendly: every value is a number at a fixed path, named after the model's joints and
    muscles, e.g. ``/arm26/state.q.elbow``, ``/arm26/state.hand.speed``,
    ``/arm26/state.f_mtu.SAV``. SI units (rad, m, N); Foxglove's ``.@degrees`` converts angles.
    """
    hand = _obj({
        "x": {"type": "number", "description": "hand x (forward) [m]"},
        "z": {"type": "number", "description": "hand z (up) [m]"},
        "speed": {"type": "number", "description": "tangential hand speed [m/s]"},
    }, description="hand (site 'hand') in the x-z plane")
    return {"$schema": _DRAFT, **_obj({
        "episode": {"type": "integer", "minimum": 0},
        "t": {"type": "number", "description": "time since the episode's start [s]"},
        "q": _named(joint_names, "rad", "joint angle"),
        "qd": _named(joint_names, "rad/s", "joint velocity"),
        "tau": _named(joint_names, "N m", "net muscle torque"),
        "hand": hand,
        "u": _named(muscle_names, "1", "stimulation"),
        "gamma": _named(muscle_names, "1", "Ca2+ concentration gamma"),
        "act": _named(muscle_names, "1", "activity a"),
        "l_ce": _named(muscle_names, "m", "contractile element length"),
        "f_mtu": _named(muscle_names, "N", "muscle-tendon force"),
    }, title="arm26.State")}


# --------------------------------------------------------------------------- foxglove schemas
_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
         "required": ["sec", "nsec"]}
_VEC3 = {"title": "foxglove.Vector3", "type": "object",
         "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER},
         "required": ["x", "y", "z"]}
_QUAT = {"title": "foxglove.Quaternion", "type": "object",
         "properties": {"x": _NUMBER, "y": _NUMBER, "z": _NUMBER, "w": _NUMBER},
         "required": ["x", "y", "z", "w"]}
_COLOR = {"title": "foxglove.Color", "type": "object",
          "properties": {"r": _NUMBER, "g": _NUMBER, "b": _NUMBER, "a": _NUMBER},
          "required": ["r", "g", "b", "a"]}
_POSE = {"title": "foxglove.Pose", "type": "object",
         "properties": {"position": _VEC3, "orientation": _QUAT},
         "required": ["position", "orientation"]}

#: foxglove.FrameTransforms (topic ``/tf``, 100 Hz): world -> shoulder -> elbow -> hand.
FRAME_TRANSFORMS_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "foxglove.FrameTransforms",
    "description": "An array of FrameTransform messages",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": {
        "title": "foxglove.FrameTransform",
        "description": "A transform between two reference frames in 3D space",
        "type": "object",
        "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                       "child_frame_id": {"type": "string"}, "translation": _VEC3,
                       "rotation": _QUAT},
        "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation",
                     "rotation"],
    }}},
    "required": ["transforms"],
}

_PRIMITIVE = {"type": "object", "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR},
              "required": ["pose", "size", "color"]}
_CYLINDER = {**_PRIMITIVE, "title": "foxglove.CylinderPrimitive",
             "properties": {**_PRIMITIVE["properties"], "bottom_scale": _NUMBER,
                            "top_scale": _NUMBER}}

#: foxglove.SceneUpdate (topic ``/arm26/scene``, once per episode): the model's visible geoms
#: attached to the transform frames. Subset of the published schema: the fields arm26 writes.
SCENE_UPDATE_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {
            "title": "foxglove.SceneEntityDeletion", "type": "object",
            "properties": {"timestamp": _TIME, "type": {"type": "integer", "enum": [0, 1]},
                           "id": {"type": "string"}}}},
        "entities": {"type": "array", "items": {
            "title": "foxglove.SceneEntity", "type": "object",
            "properties": {
                "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": {"type": "object", "title": "duration",
                             "properties": {"sec": {"type": "integer"},
                                            "nsec": {"type": "integer", "minimum": 0,
                                                     "maximum": 999999999}}},
                "frame_locked": {"type": "boolean"},
                "cubes": {"type": "array", "items": {**_PRIMITIVE,
                                                     "title": "foxglove.CubePrimitive"}},
                "spheres": {"type": "array", "items": {**_PRIMITIVE,
                                                       "title": "foxglove.SpherePrimitive"}},
                "cylinders": {"type": "array", "items": _CYLINDER},
            },
            "required": ["timestamp", "frame_id", "id", "frame_locked"]}},
    },
    "required": ["entities"],
}


# --------------------------------------------------------------------------- trajectory header
_COLUMN = {
    "type": "object",
    "properties": {
        "name": {"type": "string", "description": "the Trajectory field"},
        "dtype": {"type": "string", "description": "numpy dtype string, little-endian ('<f8')"},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0},
                  "description": "shape as stored (muscle arrays: the subsampled rows)"},
        "unit": {"type": "string"},
        "rate": {"type": "string", "enum": ["full", "muscle", "static"],
                 "description": "versions 2, 3: 'full' one row per sample, 'muscle' one row "
                                "per muscle_every samples from t = 0, 'static' not a time "
                                "series"},
        "filter": {"type": "string",
                   "enum": ["raw", "shuffle", "delta5z-shuffle", "delta-zigzag-shuffle",
                            "integral-zigzag-shuffle", "kinematic-zigzag-shuffle",
                            "dynamic-zigzag-shuffle"],
                   "description": "reversible byte transform of the column (docs/recording.md)"},
        "order": {"type": "integer", "minimum": 0,
                  "description": "delta / integral / kinematic / dynamic filters: times the "
                                 "(residual) series is differenced"},
        "predictor": {"type": "string", "enum": ["hand", "hand_vel", "tau"],
                      "description": "kinematic / dynamic filter: the prediction subtracted"},
        "derivative": {"type": "string",
                       "description": "integral filter: the column holding the time "
                                      "derivative integrated"},
        "h": {"type": "number", "exclusiveMinimum": 0,
              "description": "integral filter: row spacing [s]"},
        "weights": {"type": "array", "items": {"type": "number"}, "minItems": 1,
                    "description": "integral filter: weights of f[i], f[i-1], ... "
                                   "(Adams-Moulton)"},
        "offset": {"type": "integer", "minimum": 0,
                   "description": "byte offset of the column from the start of the body"},
        "nbytes": {"type": "integer", "minimum": 0},
    },
    "required": ["name", "dtype", "shape", "filter", "offset", "nbytes"],
    "additionalProperties": False,
}

_VEC3_LIST = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}

#: JSON header of a trajectory message (topic ``/arm26/trajectory``), versions 1 to 3.
TRAJECTORY_HEADER_SCHEMA: dict = {
    "$schema": _DRAFT,
    "title": "arm26.TrajectoryHeader",
    "description": "Header of an arm26.TrajectoryColumns message: 8-byte magic 'ARM26TRJ', "
                   "uint32 LE header length, this JSON (UTF-8), space padding to a multiple of "
                   "8 bytes, then the columns' bytes.",
    "type": "object",
    "properties": {
        "version": {"type": "integer", "enum": [1, 2, 3]},
        "index": {"type": "integer", "minimum": 0},
        "n": {"type": "integer", "minimum": 0, "description": "samples (version 2)"},
        "time": {"type": "string", "enum": ["implicit", "column"],
                 "description": "version 2: 'implicit' t = i * sample_dt (not stored), "
                                "'column' stored as the column 't'"},
        "muscle_every": {"type": "integer", "minimum": 1,
                         "description": "versions 2, 3: row step of the muscle arrays"},
        "muscles": {"type": "string", "enum": ["exact", "viewing"],
                    "description": "version 3: 'exact' the muscle arrays are columns; "
                                   "'viewing' they are not stored here (the run file's "
                                   "/arm26/state holds them to muscle_precision)"},
        "muscle_rows": {"type": "integer", "minimum": 0,
                        "description": "version 3: rows of the muscle arrays"},
        "muscle_precision": {"type": "object", "additionalProperties": {
                                 "anyOf": [{"type": "number", "minimum": 0}, {"type": "null"}]},
                             "description": "version 3, 'viewing': per muscle array, the "
                                            "largest rounding error of its viewing-channel "
                                            "copy; null: not recorded"},
        "crc32": {"type": "integer", "minimum": 0, "maximum": 4294967295,
                  "description": "version 3: CRC-32 of the columns' decoded bytes, in order"},
        "columns": {"type": "array", "items": _COLUMN},
        "fields": {"type": "object", "description": "the Trajectory's non-array fields"},
        "tuple_fields": {"type": "array", "items": {"type": "string"}},
        "body_nbytes": {"type": "integer", "minimum": 0},
        "kinematics": _obj({
            "axis": _VEC3_LIST, "shoulder": _VEC3_LIST, "elbow": _VEC3_LIST,
            "hand": _VEC3_LIST,
            "qref": {"type": "array", "items": {"type": "number"}, "minItems": 2,
                     "maxItems": 2},
            "components": {"type": "array", "items": {"type": "integer", "enum": [0, 1, 2]},
                           "minItems": 2, "maxItems": 2},
        }, description="geometry of the kinematic predictor at the reference posture qpos0 "
                       "(world frame): joint axis, shoulder and elbow anchors, hand site; "
                       "components: the (x, z) coordinates stored"),
        "dynamics": _obj({
            **{k: {"type": "number"} for k in ("J1", "J2", "K", "AB", "AxB", "Pw", "aPw", "Bw",
                                               "aBw")},
            "qref": {"type": "array", "items": {"type": "number"}, "minItems": 2,
                     "maxItems": 2},
        }, description="version 3: constants of the inverse-dynamics predictor of tau "
                       "(arm26.recording._dynamics: segment inertias, coupling, gravity)"),
    },
    "required": ["version", "index", "columns", "fields", "tuple_fields", "body_nbytes"],
    "additionalProperties": False,
}


def schema_bytes(schema: dict) -> bytes:
    """A schema as the compact UTF-8 JSON stored in the MCAP schema record."""
    return json.dumps(schema, separators=(",", ":")).encode()
