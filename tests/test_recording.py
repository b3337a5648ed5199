"""Run files (arm26.recording): round trip (muscle_series "viewing" and "exact"), MCAP interop,
schemas, crash safety, resume, corruption, re-simulation (full=True), older formats, size.
Synthetic trajectories keep most tests fast; real simulations check the codec on the simulator's
own numbers, that every cost recomputes exactly from a stored trajectory, and the bytes per
episode."""

from __future__ import annotations

import hashlib
import json
import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import jsonschema
import mujoco
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

import arm26
from arm26 import analysis, costs, tasks
from arm26.recording import (
    EPISODE_GAP,
    FULL_RATE_FIELDS,
    MUSCLE_FIELDS,
    VIEW_PRECISION,
    RecordingError,
    RunWriter,
    array_differences,
    compare_trajectories,
    decode_trajectory,
    encode_trajectory,
    muscle_time,
    predict,
    read_run,
    schemas,
)
from arm26.recording import writer as recw
from arm26.recording.codec import trajectory_header
from arm26.recording.viewing import DECIMALS, JsonRows, Viewer
from arm26.trajectory import TIME_SERIES, Trajectory

CONFIG = {"cost": "je", "task": "manifold", "optimizer": {"name": "bo", "beta": 0.01},
          "seed": 7, "budget": 5, "timestep": 0.0005}


@pytest.fixture(scope="module")
def model():
    return arm26.load_model()


def synthetic(model, seed: int, n: int = 400, status: str = "ok") -> Trajectory:
    """A trajectory with smooth, simulator-like float64 series (no physics)."""
    rng = np.random.default_rng(seed)
    dt = 0.002
    t = np.arange(n) * dt
    nj, nm = 2, model.n_muscles

    def smooth(k, scale):       # IEEE-754 + - * only: the same bits on every machine
        w = rng.uniform(0.5, 3.0, k)
        x = w * t[:, None] + rng.uniform(-1.0, 1.0, k)
        return scale * (x - x * x * x / 6.0) + rng.uniform(-1.0, 1.0, k)

    q = smooth(nj, 0.5)
    u = rng.uniform(size=nm)
    return Trajectory(
        t=t, q=q, qd=smooth(nj, 2.0), qdd=smooth(nj, 20.0), hand=smooth(2, 0.3),
        hand_vel=smooth(2, 1.0), u=u, gamma=np.abs(smooth(nm, 0.3)), act=np.abs(smooth(nm, 0.3)),
        l_ce=0.1 + 0.01 * smooth(nm, 1.0), v_ce=smooth(nm, 0.05), l_mtu=0.3 + smooth(nm, 0.01),
        f_mtu=500 + smooth(nm, 300.0), tau=smooth(nj, 20.0), status=status,
        settle_time=float(t[-1]) if status == "ok" else None, u0=rng.uniform(size=nm) * 0.01,
        dt=0.0005, sample_dt=dt, muscle_names=model.muscle_names, joint_names=model.joint_names,
        duration=None, meta={"sample_dt": dt, "timestep": 0.0005, "time_cap": 5.0})


def summary(traj: Trajectory, J: float) -> dict:
    return {"u": [float(x) for x in traj.u], "J_total": J,
            "costs": {"task": 0.25 * J, "je": 75.0 * J}, "optimizer": {"beta": 0.01}}


def assert_same(a: Trajectory, b: Trajectory) -> None:
    """Bit for bit: every array (dtype, shape, bytes) and every other field."""
    for k in list(TIME_SERIES) + ["u", "u0"]:
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert x.tobytes() == y.tobytes(), k
    assert a.scalar_fields() == b.scalar_fields()
    assert a.meta == b.meta


def assert_stored(orig: Trajectory, back: Trajectory, every: int = 5,
                  mode: str = "exact") -> None:
    """``back`` is ``orig`` as a run file stores it: t and the full-rate fields bit for bit at
    every sample, the muscle fields at every ``every``-th sample (``mode`` "exact": bit for
    bit; "viewing": gamma, act, l_ce, f_mtu within VIEW_PRECISION, v_ce and l_mtu NaN),
    everything else exactly; meta gains ``muscle_every``, ``muscle_series`` and
    ``muscle_precision``."""
    for k in ("t",) + FULL_RATE_FIELDS + ("u", "u0"):
        x, y = getattr(orig, k), getattr(back, k)
        assert x.dtype == y.dtype and x.shape == y.shape, k
        assert x.tobytes() == y.tobytes(), k
    for k in MUSCLE_FIELDS:
        x, y = np.ascontiguousarray(getattr(orig, k)[::every]), getattr(back, k)
        assert x.dtype == y.dtype and x.shape == y.shape, k
        if mode == "exact":
            assert x.tobytes() == y.tobytes(), k
        elif VIEW_PRECISION[k] is None:
            assert np.isnan(y).all(), k
        else:
            assert np.all(np.abs(x - y) <= VIEW_PRECISION[k] + 1e-15 * np.abs(x)), k
    assert orig.scalar_fields() == back.scalar_fields()
    precision = ({k: 0.0 for k in MUSCLE_FIELDS} if mode == "exact" else VIEW_PRECISION)
    assert back.meta == {**orig.meta, "muscle_every": every, "muscle_series": mode,
                         "muscle_precision": precision}
    assert muscle_time(back).tobytes() == orig.t[::every].tobytes()


def write_run(path, model, trajs, Js, config=CONFIG, muscle_series="viewing") -> list[dict]:
    with RunWriter(path, config, model, muscle_series=muscle_series) as w:
        return [w.write_episode(k, tr, summary(tr, J)) for k, (tr, J) in
                enumerate(zip(trajs, Js, strict=True))]


# --------------------------------------------------------------------------- codec
@pytest.mark.parametrize("kinematic", [True, False])
@pytest.mark.parametrize("n", [0, 1, 3, 6, 7, 11, 250])
def test_codec_round_trip_is_bit_exact(model, n, kinematic):
    tr = synthetic(model, 1, n=max(n, 1))
    if n == 0:
        tr = Trajectory(**{**{f: getattr(tr, f) for f in tr.__dataclass_fields__},
                           **{k: getattr(tr, k)[:0] for k in TIME_SERIES}})
    if n > 5:  # awkward values: NaN, infinities, -0.0, denormals, extremes, sign flips
        tr.q[2, 0] = np.nan
        tr.qd[3, 1] = np.inf
        tr.qdd[4, 0] = -np.inf
        tr.tau[1, 0] = -0.0
        tr.hand[5, 1] = 5e-324
        tr.hand[3, 0] = np.nan
        tr.hand_vel[4, 1] = -np.inf
        tr.hand_vel[1, 0] = -0.0
        tr.f_mtu[0, 0] = np.finfo(float).max
        tr.l_ce[:, 1] = np.where(np.arange(tr.n) % 2, -1.0, 1.0) * 1e-300
        tr.act[5, 2] = np.nan                  # on the 100 Hz grid
        tr.v_ce[3, 2] = np.nan                 # off it: not stored
    consts = predict.constants(model)
    msg = encode_trajectory(tr, 3, consts if kinematic else None)
    header, _ = trajectory_header(msg)
    jsonschema.validate(header, schemas.TRAJECTORY_HEADER_SCHEMA)
    predicted = {c["name"]: c["predictor"] for c in header["columns"] if "predictor" in c}
    assert "t" not in {c["name"] for c in header["columns"]} and header["time"] == "implicit"
    assert predicted == {"q": "integral", "qd": "integral",   # integrals of qd, qdd: always
                         **({k: k for k in ("hand", "hand_vel", "tau")} if kinematic else {})}
    back = decode_trajectory(msg)
    assert_stored(tr, back)
    again = decode_trajectory(encode_trajectory(back, 3, consts))  # a read trajectory re-encodes
    assert_same(back, again)


def test_codec_stores_an_irregular_time_grid(model):
    tr = synthetic(model, 2, n=40)
    tr.t[7] += 1e-9
    msg = encode_trajectory(tr, 0, predict.constants(model))
    header, _ = trajectory_header(msg)
    assert header["time"] == "column" and header["columns"][0]["name"] == "t"
    assert_stored(tr, decode_trajectory(msg))


def test_codec_refuses_muscle_arrays_of_an_unknown_length(model):
    tr = synthetic(model, 2, n=40)
    tr.act = tr.act[:13]
    with pytest.raises(ValueError, match="muscle arrays"):
        encode_trajectory(tr)


#: Constants of the predictions (predict.constants' layout), exact binary fractions.
PREDICT_CONSTANTS = {"axis": [0.0, -1.0, 0.0], "shoulder": [0.0, 0.0, 0.0],
                     "elbow": [0.0, 0.0, -0.3125], "hand": [0.0, 0.0, -0.59375],
                     "qref": [0.0, 0.125], "J1": 0.25, "J2": 0.078125, "K": 1.625, "AB": 0.0625,
                     "AxB": 0.0009765625, "Pw": 0.3125, "aPw": -8.4375, "Bw": 0.015625,
                     "aBw": -2.875}
#: SHA-256 of the predictions of PREDICT_CONSTANTS from the inputs of the test below: the
#: predictions use IEEE-754 + - * only, so these bits are the same on every machine (a
#: decoder computing them differently would fail the message's CRC, not return wrong values).
PREDICT_DIGEST = "a0b11628cef6ef4fd5130839fe24cf3e650592f19b62e02f60ef4a2504f15ef3"
#: ... and of the integral steps (the increments q and qd are predicted by) of qd and qdd.
INTEGRAL_DIGEST = "2fd63299aa2d9cdf90f6c4c925cf8a54debab09e3e5a8fe1ef776ad6d2a8b3f2"


def test_predictions_are_reproducible_and_accurate(model):
    """sin/cos are within 1 ulp of libm's; the predictions' bits are the stored digest; on a
    simulated episode hand, hand_vel and tau are predicted to rounding."""
    x = np.linspace(-12.0, 12.0, 20001)
    s, c = predict.sincos(x)
    assert np.max(np.abs(s - np.sin(x)) / np.spacing(1.0)) <= 1.0
    assert np.max(np.abs(c - np.cos(x)) / np.spacing(1.0)) <= 1.0
    i = np.arange(97.0)                # inputs from exact arithmetic only
    q = np.column_stack([-1.0 + 0.0375 * i, 2.6 - 0.027 * i])
    qd = np.column_stack([-9.0 + 0.1875 * i, 0.5 - 0.0101 * i * i])
    qdd = np.column_stack([3.0 - 0.125 * i, -7.5 + 0.0625 * i])
    q[5, 0], qd[7, 1] = np.nan, np.inf                   # non-finite predictions become 0
    p = predict.predict(PREDICT_CONSTANTS, q, qd, qdd)
    digest = hashlib.sha256(b"".join(p[k].tobytes() for k in ("hand", "hand_vel", "tau")))
    assert digest.hexdigest() == PREDICT_DIGEST
    qd[7, 1] = 0.5 - 0.0101 * 49.0
    steps = predict.integral_steps(np.concatenate([qd, qdd], axis=1), 0.002)
    assert hashlib.sha256(steps.tobytes()).hexdigest() == INTEGRAL_DIGEST
    assert p["hand"][5].tolist() == [0.0, 0.0] and p["tau"][7, 0] == 0.0
    tr = arm26.simulate(model, np.full(model.n_muscles, 0.4), duration=0.2)
    p = predict.predict(predict.constants(model), tr.q, tr.qd, tr.qdd)
    assert np.max(np.abs(p["hand"] - tr.hand)) < 1e-15
    assert np.max(np.abs(p["hand_vel"] - tr.hand_vel)) < 1e-14
    # tau = M(q) qdd + c(q, qd) + g(q): what MuJoCo's forward dynamics inverted, to rounding
    assert np.max(np.abs(p["tau"] - tr.tau)) < 1e-12 * np.max(np.abs(tr.tau))


def test_codec_on_a_simulated_episode(model):
    tr = arm26.simulate(model, np.full(model.n_muscles, 0.3), duration=0.3)
    assert_stored(tr, decode_trajectory(encode_trajectory(tr, 0, predict.constants(model))))


def _foxglove_parsable(schema: dict, where: str = "") -> None:
    """What Foxglove's JSON-schema topic parser accepts: every object lists its properties,
    every property has one plain type (no anyOf/oneOf/type lists)."""
    assert not {"anyOf", "oneOf", "allOf"} & set(schema), where
    assert isinstance(schema.get("type"), str), where
    if schema["type"] == "object":
        assert isinstance(schema.get("properties"), dict) and schema["properties"], where
        for k, v in schema["properties"].items():
            _foxglove_parsable(v, f"{where}.{k}")
    if schema["type"] == "array":
        _foxglove_parsable(schema["items"], f"{where}[]")


def test_schemas_are_valid_json_schemas(model):
    arm26_schemas = (schemas.EPISODE_SCHEMA, schemas.RUN_SCHEMA,
                     schemas.state_schema(model.joint_names, model.muscle_names))
    for s in arm26_schemas + (schemas.TRAJECTORY_HEADER_SCHEMA,
                              schemas.foxglove_schema("SceneUpdate"),
                              schemas.foxglove_schema("FrameTransforms")):
        jsonschema.Draft202012Validator.check_schema(s)
    for s in arm26_schemas:
        _foxglove_parsable(s, s["title"])
    # the fields the constrained optimisation adds are typed
    props = schemas.EPISODE_SCHEMA["properties"]
    assert {k: props[k]["type"] for k in ("rest_gap", "rest_x", "rest_z", "feasible")} == {
        "rest_gap": "number", "rest_x": "number", "rest_z": "number", "feasible": "boolean"}
    for k in ("y", "J_eq7", "rest_miss", "miss"):
        assert props[k]["type"] == "number"
    assert props["missed"]["type"] == props["rest_ok"]["type"] == "boolean"
    config = schemas.RUN_SCHEMA["properties"]["config"]["properties"]
    constraint = config["constraint"]
    assert constraint["type"] == "object"
    assert constraint["properties"]["mode"]["type"] == "string"
    assert constraint["properties"]["tol"]["type"] == "number"
    # Foxglove's published schemas, verbatim: SceneEntity requires every primitive list
    entity = schemas.foxglove_schema("SceneUpdate")["properties"]["entities"]["items"]
    assert {"metadata", "arrows", "models", "texts"} <= set(entity["required"])


def test_json_messages_keep_what_javascript_cannot_hold():
    """Non-finite floats, integers beyond 2^53 and nulls are left out of a JSON message's typed
    fields and listed in "literals"; reading restores them exactly."""
    from arm26.recording.common import message_json, message_value
    obj = {"J_total": math.nan, "u": [0.5, 0.25], "endpoint": [math.inf, 0.1],
           "opt": {"state": {"rng": {"state": 2 ** 127 - 1, "inc": 3}}, "a/b~": None},
           "costs": {"je": -math.inf, "task": 1.0}, "ok": True}
    data = message_json(obj)
    plain = json.loads(data)                  # strict JSON: no NaN literal
    assert "J_total" not in plain and "endpoint" not in plain and plain["u"] == [0.5, 0.25]
    assert plain["opt"] == {"state": {"rng": {"inc": 3}}} and plain["costs"] == {"task": 1.0}
    assert sorted(plain["literals"]) == sorted([
        "/J_total NaN", "/endpoint [Infinity,0.1]", f"/opt/state/rng/state {2 ** 127 - 1}",
        "/opt/a~1b~0 null", "/costs/je -Infinity"])
    back = message_value(data)
    assert math.isnan(back.pop("J_total")) and math.isnan(obj.pop("J_total"))
    assert back == obj


# --------------------------------------------------------------------------- round trip
@pytest.fixture(scope="module", params=["viewing", "exact"])
def run_file(tmp_path_factory, model, request):
    path = tmp_path_factory.mktemp("rec") / f"run-{request.param}.mcap"
    trajs = [synthetic(model, s, n=300 + 50 * s) for s in range(3)]
    trajs.append(synthetic(model, 9, n=200, status="failed:nonfinite"))
    trajs[-1].q[-1, :] = np.nan            # a failed episode's last sample
    Js = [0.5, 0.25, math.inf, 0.3]
    recorded = write_run(path, model, trajs, Js, muscle_series=request.param)
    return path, trajs, Js, recorded, request.param


def test_round_trip(run_file, model):
    path, trajs, Js, recorded, mode = run_file
    run = read_run(path)
    assert run.complete and len(run) == 4
    assert run.config == CONFIG
    assert run.muscle_series == mode
    assert run.model_xml == model.xml and run.model_sha256 == model.sha256
    assert run.model().muscle_names == model.muscle_names
    assert run.episodes == recorded
    for i in (2, 0, 3, 1):                               # lazily, in any order
        assert_stored(trajs[i], run.trajectory(i), mode=mode)
    for e, tr, J in zip(run.episodes, trajs, Js, strict=True):
        assert e["J_total"] == J                         # exact, inf included
        assert e["u"] == [float(x) for x in tr.u]        # exact float64
        assert e["status"] == tr.status
        assert e["endpoint"] == [float(x) for x in tr.hand[-1]]
    assert [e["best_index"] for e in run.episodes] == [0, 1, 1, 1]
    assert [e["is_best"] for e in run.episodes] == [True, True, False, False]
    assert run.best() == 1
    assert "settle_time" not in run.episodes[3]
    assert run.end["status"] == "finished"


def test_metadata_and_environment(run_file, model):
    path = run_file[0]
    run = read_run(path)
    env = run.environment
    assert env["mujoco_version"] == mujoco.__version__
    assert env["numpy_version"] == np.__version__
    assert env["arm26_version"] == arm26.__version__
    assert "python_version" in env and "created_utc" in env
    meta = run.metadata["arm26.model"]
    assert meta["sha256"] == model.sha256
    assert json.loads(run.metadata["arm26.config"]["seed"]) == 7


def test_official_mcap_reader_and_schemas(run_file, model):
    """mcap's own reader (CRCs checked) reads every message; every JSON message validates
    against the schema of its channel; /arm26/state runs at 50 Hz, /tf at 25 Hz; every chunk
    is zstd-compressed and carries its CRC."""
    path, trajs = run_file[0], run_file[1]
    counts: dict[str, int] = {}
    validators = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary_ = reader.get_summary()
        assert summary_ is not None and summary_.statistics.message_count > 0
        assert [a.name for a in reader.iter_attachments()] == ["model.xml"]
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.message_encoding != "json":
                assert channel.topic == "/arm26/trajectory"
                assert channel.message_encoding == schema.encoding == "x-arm26-columns"
                jsonschema.validate(trajectory_header(message.data)[0],
                                    json.loads(schema.data))
                continue
            assert schema.encoding == "jsonschema"
            if schema.id not in validators:
                validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            validators[schema.id].validate(json.loads(message.data))
    # the published Foxglove schemas, verbatim, on their channels
    assert {s.name: json.loads(s.data) for s in summary_.schemas.values()
            if s.name.startswith("foxglove.")} == {
        "foxglove.SceneUpdate": schemas.foxglove_schema("SceneUpdate"),
        "foxglove.FrameTransforms": schemas.foxglove_schema("FrameTransforms")}
    assert all(c.uncompressed_crc != 0 for c in _chunks(path))           # chunk CRCs written
    shown = [int(np.isfinite(tr.q[Viewer.sample_indices(tr)]).all(1).sum()) for tr in trajs]
    assert counts == {"/arm26/run": 1, "/arm26/episode": 4, "/arm26/trajectory": 4,
                      "/arm26/scene": 4, "/arm26/state": sum(shown),
                      "/tf": sum(len(range(0, k, 2)) + (k % 2 == 0) for k in shown)}
    idx = Viewer.sample_indices(trajs[0])
    assert np.allclose(np.diff(trajs[0].t[idx][:-1]), 0.02)      # 50 Hz
    assert all(c.compression == "zstd" for c in _chunks(path))


def _chunks(path: Path) -> list:
    """The chunk records of a file (mcap's stream reader)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    with open(path, "rb") as f:
        return [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]


def test_timeline_and_state_values(run_file, model):
    path, trajs = run_file[0], run_file[1]
    run = read_run(path)
    starts = [e["t_start_ns"] for e in run.episodes]
    for k in range(1, len(starts)):
        gap = starts[k] - starts[k - 1] - round(run.episodes[k - 1]["duration"] * 1e9)
        assert gap == round(EPISODE_GAP * 1e9)
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=["/arm26/state"]):
            s = json.loads(message.data)
            e = run.episodes[s["episode"]]
            assert message.log_time == e["t_start_ns"] + round(s["t"] * 1e9)
            tr = trajs[s["episode"]]
            k = int(round(s["t"] / tr.sample_dt))
            assert s["q"][model.joint_names[1]] == pytest.approx(tr.q[k, 1], abs=5e-5)
            assert s["tau"][model.joint_names[0]] == pytest.approx(tr.tau[k, 0], abs=5e-3)
            assert s["hand"]["z"] == pytest.approx(tr.hand[k, 1], abs=5e-5)
            assert s["hand"]["speed"] == pytest.approx(tr.hand_speed[k], abs=5e-6)
            assert s["u"][model.muscle_names[2]] == pytest.approx(tr.u[2], abs=5e-7)
            for f in ("gamma", "act", "l_ce", "f_mtu"):      # shown to DECIMALS
                assert abs(s[f][model.muscle_names[3]] - getattr(tr, f)[k, 3]) \
                    <= 0.5 * 10.0 ** -DECIMALS[f] * (1 + 1e-9)


def test_frame_transforms_match_mujoco(model):
    """world -> shoulder -> elbow -> hand composed from the /tf transforms puts the hand where
    MuJoCo does; both joints turn about -y."""
    viewer = Viewer(model)
    assert [c for _, c, *_ in viewer.frames] == ["shoulder", "elbow", "hand"]
    m = model.mj_model
    assert np.allclose(m.jnt_axis, [0, -1, 0])
    rng = np.random.default_rng(3)
    q = rng.uniform([-0.5, 0.1], [2.0, 2.5], size=(5, 2))
    poses = viewer.frame_poses(q)
    d = mujoco.MjData(m)
    for k in range(len(q)):
        pos, mat = np.zeros(3), np.eye(3)
        for trans, rot in poses:
            r = np.zeros(9)
            mujoco.mju_quat2Mat(r, rot[k])
            pos = pos + mat @ trans[k]
            mat = mat @ r.reshape(3, 3)
        d.qpos[:] = q[k]
        mujoco.mj_kinematics(m, d)
        assert np.allclose(pos, d.site_xpos[model.hand_site_id], atol=1e-12)



def test_json_rows_render_fixed_decimals():
    """JsonRows writes each slot with its decimals, right-aligned to one width per call (the
    leading spaces are JSON whitespace): the numbers of Python's formatting, the same text for
    -0.0 and 0, a minus sign only when the rounded value is negative."""
    rows = JsonRows({"a": 3, "b": 0, "c": 5})
    X = np.array([[0.0, 0.0, -0.0], [1.5, -12.0, 0.000004], [-0.0004, 123456.0, -3.25],
                  [-7.0625, 9.0, 1e-7], [999.9995, -1.0, 2.5]])
    out = [bytes(r) for r in rows.render(X)]
    assert len({len(r) for r in out}) == 1
    for r, x in zip(out, X, strict=True):
        got = json.loads(r)
        assert list(got) == ["a", "b", "c"]
        for k, v, d in zip("abc", x, (3, 0, 5), strict=True):
            assert got[k] == float(f"{v:.{d}f}"), (k, v)
    assert out[2].startswith(b'{"a":    0.000,')    # -0.0004 rounds to 0: no sign
    assert rows.finite_rows(np.array([[np.nan, 1, 1], [1e13, 1, 1], [1, 1, 1]])).tolist() == \
        [False, False, True]


def test_state_rows_in_layout_order(model):
    viewer = Viewer(model)
    tr = synthetic(model, 5, n=120)
    idx = Viewer.sample_indices(tr)
    X = viewer.state_rows(tr, idx, 7)
    nj, nm = 2, model.n_muscles
    expect = np.column_stack(
        [np.full(idx.size, 7.0), tr.t[idx], tr.q[idx], tr.qd[idx], tr.tau[idx], tr.hand[idx],
         np.hypot(tr.hand_vel[idx, 0], tr.hand_vel[idx, 1]), np.tile(tr.u, (idx.size, 1))]
        + [getattr(tr, f)[idx] for f in ("gamma", "act", "l_ce", "f_mtu")])
    assert X.shape == expect.shape == (idx.size, 2 + 3 * nj + 3 + 5 * nm)
    np.testing.assert_array_equal(X, expect)


def test_scene_shows_the_segments_trunk_and_bar(model):
    """/arm26/scene holds every visible geom of the model (the capsule segments as a cylinder
    and two end spheres, the trunk box, the bar cylinder) and the hand sphere, each attached to
    the frame of its body."""
    scene = json.loads(Viewer(model).scene(1_500_000_000))
    jsonschema.validate(scene, schemas.foxglove_schema("SceneUpdate"))
    shapes = {e["frame_id"]: {k: len(v) for k, v in e.items() if isinstance(v, list) and v}
              for e in scene["entities"]}
    assert shapes == {"world": {"cubes": 1, "cylinders": 1},
                      "shoulder": {"cylinders": 1, "spheres": 2},
                      "elbow": {"cylinders": 1, "spheres": 2}, "hand": {"spheres": 1}}
    assert scene["entities"][0]["timestamp"] == {"sec": 1, "nsec": 500_000_000}

# --------------------------------------------------------------------------- writer checks
def test_writer_refuses_bad_input(tmp_path, model):
    tr = synthetic(model, 0, n=50)
    path = tmp_path / "w.mcap"
    with RunWriter(path, CONFIG, model) as w:
        with pytest.raises(ValueError, match="out of order"):
            w.write_episode(1, tr, summary(tr, 1.0))
        with pytest.raises(ValueError, match="J_total"):
            w.write_episode(0, tr, {"u": [0.0] * 6})
        with pytest.raises(TypeError, match="object"):
            w.write_episode(0, tr, {"J_total": 1.0, "bad": object()})
        w.write_episode(0, tr, summary(tr, 1.0))
    with pytest.raises(FileExistsError, match="overwrite"):
        RunWriter(path, CONFIG, model)
    with pytest.raises(TypeError, match="JSON"):
        RunWriter(tmp_path / "x.mcap", {"f": object()}, model)
    assert len(read_run(path)) == 1


def test_background_sync_interval(tmp_path, model, monkeypatch):
    """fdatasync: after every episode with sync_interval 0; with the default interval at the
    first episode and again only once the interval has passed; always at close; the file is the
    same whatever the syncing."""
    synced = []
    monkeypatch.setattr(recw, "_fdatasync", lambda fd: synced.append(fd))
    clock = [100.0]
    monkeypatch.setattr(recw, "_monotonic", lambda: clock[0])
    trajs = [synthetic(model, k, n=60) for k in range(4)]
    files = {}
    for interval in (0.0, recw.SYNC_INTERVAL):
        path = tmp_path / f"s{interval}.mcap"
        with RunWriter(path, CONFIG, model, sync_interval=interval) as w:
            w._pool.shutdown(wait=True)              # run the background syncs at once
            w._pool = recw.ThreadPoolExecutor(max_workers=1)
            opened = len(synced)
            counts = []
            for k, tr in enumerate(trajs):
                clock[0] += 0.4                      # 0.4 s per episode
                w.write_episode(k, tr, summary(tr, float(k)))
                w._wait_sync()
                counts.append(len(synced) - opened)
        assert len(synced) > opened + counts[-1]     # and at close
        files[interval] = counts
        assert [e["J_total"] for e in read_run(path).episodes] == [0.0, 1.0, 2.0, 3.0]
    assert files[0.0] == [1, 2, 3, 4]
    assert files[recw.SYNC_INTERVAL] == [1, 1, 1, 2]   # at 0.4 s, then 1.2 s after it
    with pytest.raises(ValueError, match="sync_interval"):
        RunWriter(tmp_path / "bad.mcap", CONFIG, model, sync_interval=-1)
    def messages(path):
        with open(path, "rb") as f:
            return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(
                topics=["/arm26/trajectory", "/arm26/state", "/tf", "/arm26/episode"])]

    assert messages(tmp_path / "s0.0.mcap") == messages(tmp_path / f"s{recw.SYNC_INTERVAL}.mcap")


def test_muscle_series_choice_and_older_formats(tmp_path, model):
    """muscle_series is "viewing" or "exact" (else ValueError); a file of an older format (the
    format-3 recorder, kept in tools/) gets a message naming its format and what to do."""
    tr = synthetic(model, 1, n=60)
    with pytest.raises(ValueError, match="muscle_series"):
        RunWriter(tmp_path / "bad.mcap", CONFIG, model, muscle_series="float32")
    assert not (tmp_path / "bad.mcap").exists()
    write_run(tmp_path / "new.mcap", model, [tr], [1.0])
    meta = read_run(tmp_path / "new.mcap").metadata["arm26.recording"]
    assert meta["muscle_series"] == "viewing" and meta["trajectory_version"] == "5"
    sys.path.insert(0, str(Path(__file__).parents[1] / "tools"))
    try:
        import recording_v3_baseline as v3
    finally:
        sys.path.pop(0)
    with v3.RunWriter(tmp_path / "v3.mcap", CONFIG, model) as w:
        w.write_episode(0, tr, summary(tr, 1.0))
    with pytest.raises(RecordingError, match=r"v3\.mcap: file format 'arm26\.run/3'.*reads "
                                             r"arm26\.run/5 only\. Re-run"):
        read_run(tmp_path / "v3.mcap")


def test_a_format_4_file_is_refused_with_what_to_do(tmp_path, model, monkeypatch):
    """Format 4 (arm26 until format 5) is no longer read: the message names the format, to
    re-record, and the last commit that reads it; resuming refuses it the same way."""
    monkeypatch.setattr(recw, "FORMAT", "arm26.run/4")
    tr = synthetic(model, 1, n=60)
    write_run(tmp_path / "v4.mcap", model, [tr], [1.0])
    monkeypatch.undo()
    before = (tmp_path / "v4.mcap").read_bytes()
    message = (r"v4\.mcap: file format 'arm26\.run/4'; this version of arm26 reads "
               r"arm26\.run/5 only\. Re-run the experiment.*arm26\.run/4: arm26 up to git "
               r"commit 16f6213")
    with pytest.raises(RecordingError, match=message):
        read_run(tmp_path / "v4.mcap")
    with pytest.raises(RecordingError, match=message):
        RunWriter.resume(tmp_path / "v4.mcap")
    assert (tmp_path / "v4.mcap").read_bytes() == before
    assert not (tmp_path / "v4.mcap.tmp").exists()


# --------------------------------------------------------------------------- corruption
def _flip(src: Path, dst: Path, offset: int) -> Path:
    data = bytearray(src.read_bytes())
    data[offset] ^= 0xFF
    dst.write_bytes(bytes(data))
    return dst


def test_not_mcap_and_corrupted_files(tmp_path, run_file, model):
    path = run_file[0]
    text = tmp_path / "notes.mcap"
    text.write_text("this is not an MCAP file\n")
    with pytest.raises(RecordingError, match=r"notes\.mcap.*not an MCAP file"):
        read_run(text)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(RecordingError, match=r"empty\.mcap.*empty"):
        read_run(empty)
    with pytest.raises(FileNotFoundError):
        read_run(tmp_path / "missing.mcap")
    other = tmp_path / "other.mcap"          # valid MCAP, not an arm26 run
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        w.add_message(w.register_channel("/x", "json", sid), 0, b"{}", 0)
        w.finish()
    with pytest.raises(RecordingError, match=r"other\.mcap.*no arm26 run configuration"):
        read_run(other)

    run = read_run(path)
    start, length = _span(path, run._chunks[1][0][0])    # episode 1's trajectory chunk
    bad = _flip(path, tmp_path / "bad_traj.mcap", start + length // 2)
    damaged = read_run(bad)                   # found when that trajectory is read
    assert len(damaged) == 4
    with pytest.raises(RecordingError, match=r"bad_traj\.mcap: episode 1: damaged"):
        damaged.trajectory(1)
    with pytest.raises(RecordingError, match=r"bad_traj\.mcap: 1 damaged episode\(s\): episode 1"):
        read_run(bad, validate=True)
    damaged.trajectory(0)                     # the other episodes stay readable

    data = path.read_bytes()
    xml_at = data.find(model.xml.encode()[:200])
    bad = _flip(path, tmp_path / "bad_model.mcap", xml_at + 100)
    with pytest.raises(RecordingError, match=r"bad_model\.mcap.*(SHA-256|corrupted)"):
        read_run(bad)
    # the configuration (metadata, which has no CRC) is checked against /arm26/run
    data = path.read_bytes()
    at = data.find(b'"seed":7')
    bad = tmp_path / "bad_config.mcap"
    bad.write_bytes(data[:at] + b'"seed":8' + data[at + 8:])
    with pytest.raises(RecordingError, match=r"bad_config\.mcap: corrupted: the arm26\.config"):
        read_run(bad)
    # damage episode 2's summary chunk: read_run itself fails, naming the episode
    start, length = _span(path, run._chunks[2][-1][0])
    bad = _flip(path, tmp_path / "bad_summary.mcap", start + length - 3)
    with pytest.raises(RecordingError, match=r"bad_summary\.mcap: episode 2: damaged summary"):
        read_run(bad)
    # damage the summary section: the file is indexed by walking it, with a warning
    with open(path, "rb") as f:
        f.seek(-8 - 20, 2)
        summary_start = struct.unpack("<Q", f.read(8))[0]
    bad = _flip(path, tmp_path / "bad_index.mcap", summary_start + 40)
    with pytest.warns(RuntimeWarning, match="summary section is damaged"):
        again = read_run(bad)
    assert again.episodes == run.episodes
    assert_same(again.trajectory(3), run.trajectory(3))


def _span(path: Path, offset: int) -> tuple[int, int]:
    """(start, length) of the record at ``offset``."""
    with open(path, "rb") as f:
        f.seek(offset)
        return offset, 9 + struct.unpack("<BQ", f.read(9))[1]


def test_every_truncation_reads_a_prefix(tmp_path, model):
    """Cut a run file anywhere: it reads as a prefix of its episodes, with a warning that names
    the file (or, inside the header, raises RecordingError)."""
    path = tmp_path / "full.mcap"
    trajs = [synthetic(model, s, n=120) for s in range(3)]
    recorded = write_run(path, model, trajs, [3.0, 2.0, 1.0])
    data = path.read_bytes()
    with open(path, "rb") as f:
        att = make_reader(f).get_summary().attachment_indexes[0]
    header_end = att.offset + att.length          # configuration, metadata, model
    cut_path = tmp_path / "cut.mcap"
    seen = set()
    for cut in sorted(set(np.linspace(0, len(data) - 1, 97).astype(int)) | {len(data) - 1}):
        cut_path.write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                run = read_run(cut_path)
            except RecordingError as exc:
                assert "cut.mcap" in str(exc)
                assert cut < header_end           # only inside the header
                continue
        assert any("cut.mcap" in str(c.message) and "incomplete" in str(c.message)
                   for c in caught)
        assert run.episodes == recorded[:len(run)]
        for i in range(len(run)):
            assert_stored(trajs[i], run.trajectory(i), mode="viewing")
        seen.add(len(run))
    assert seen == {0, 1, 2, 3}


# --------------------------------------------------------------------------- crash + resume
CHILD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    import arm26
    from arm26.recording import RunWriter
    from test_recording import synthetic, summary, CONFIG
    model = arm26.load_model()
    w = RunWriter({path!r}, CONFIG, model)
    for k in range({n}):
        tr = synthetic(model, k, n=250)
        w.write_episode(k, tr, summary(tr, 1.0 / (k + 1)))
        print("wrote", k, flush=True)
    time.sleep(60)   # never closes: the parent kills us
""")


def reference_run(model, n: int) -> tuple[list[Trajectory], list[float]]:
    trajs = [synthetic(model, k, n=250) for k in range(n)]
    return trajs, [1.0 / (k + 1) for k in range(n)]


def test_sigkill_then_read_and_resume(tmp_path, model):
    """A writer killed with SIGKILL keeps every episode it reported written; the file reads
    with a warning and resumes to the same file content as an uninterrupted run."""
    path = tmp_path / "killed.mcap"
    n_total = 8
    code = CHILD.format(tests=str(Path(__file__).parent), path=str(path), n=n_total)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                            cwd=Path(__file__).parents[1])
    written = -1
    deadline = time.monotonic() + 120
    try:
        while written < 2 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            written = int(line.split()[1])
        time.sleep(0.003)                      # somewhere inside a later episode
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert written >= 2, "the child did not get going"
    with pytest.warns(RuntimeWarning, match=r"killed\.mcap.*incomplete"):
        run = read_run(path)
    assert not run.complete
    assert written + 1 <= len(run) <= n_total
    trajs, Js = reference_run(model, n_total)
    for i in range(len(run)):
        assert_stored(trajs[i], run.trajectory(i), mode="viewing")

    with pytest.warns(RuntimeWarning, match="killed.mcap"):
        w = RunWriter.resume(path, config=CONFIG, model=model)
    kept = w.n_episodes
    assert kept == len(run)
    # what an optimiser needs to be re-told, exactly
    assert [e["u"] for e in w.episodes] == [[float(x) for x in t.u] for t in trajs[:kept]]
    assert [e["J_total"] for e in w.episodes] == Js[:kept]
    for k in range(kept, n_total):
        w.write_episode(k, trajs[k], summary(trajs[k], Js[k]))
    w.close()

    ref = tmp_path / "uninterrupted.mcap"
    write_run(ref, model, trajs, Js)
    a, b = read_run(path), read_run(ref)
    assert a.complete and len(a) == n_total and len(a.resumes) == 1
    assert a.episodes == b.episodes
    for i in range(n_total):
        assert_same(a.trajectory(i), b.trajectory(i))
    assert not path.with_name(path.name + ".tmp").exists()
    # every message, the viewing channels of the copied episodes included
    assert all_messages(path) == all_messages(ref)


def all_messages(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, log time, data) of every message but /arm26/run (it holds the environment)."""
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()
                if c.topic != "/arm26/run"]


def test_resume_a_finished_run_and_checks(tmp_path, model):
    path = tmp_path / "done.mcap"
    trajs = [synthetic(model, s, n=100) for s in range(3)]
    write_run(path, model, trajs[:2], [2.0, 1.0])
    with pytest.raises(ValueError, match="config differs.*seed"):
        RunWriter.resume(path, config={**CONFIG, "seed": 8})
    with warnings.catch_warnings():
        warnings.simplefilter("error")            # a finished file resumes without warning
        w = RunWriter.resume(path)
    assert w.n_episodes == 2
    s = w.write_episode(2, trajs[2], summary(trajs[2], 0.5))
    assert s["best_index"] == 2 and s["is_best"]
    assert s["t_start_ns"] > w.episodes[1]["t_start_ns"]
    w.close()
    run = read_run(path)
    assert len(run) == 3 and run.complete
    assert_stored(trajs[2], run.trajectory(2), mode="viewing")
    ref = tmp_path / "ref.mcap"
    write_run(ref, model, trajs, [2.0, 1.0, 0.5])
    assert all_messages(path) == all_messages(ref)
    with pytest.raises(ValueError, match="muscle_series 'exact' differs"):
        RunWriter.resume(path, muscle_series="exact")
    exact = tmp_path / "exact.mcap"                  # an "exact" run resumes as one
    write_run(exact, model, trajs[:2], [2.0, 1.0], muscle_series="exact")
    w = RunWriter.resume(exact, muscle_series="exact")
    assert w.muscle_series == "exact"
    w.write_episode(2, trajs[2], summary(trajs[2], 0.5))
    w.close()
    assert_stored(trajs[2], read_run(exact).trajectory(2), mode="exact")


# --------------------------------------------------------------------------- real episodes
@pytest.fixture(scope="module")
def simulated_trajectories(model):
    """Real episodes: two fixed-duration (1 s, 0.4 s), one free-duration."""
    rng = np.random.default_rng(11)
    us = rng.uniform(0.05, 0.7, size=(3, model.n_muscles))
    return [arm26.simulate(model, us[0], duration=1.0), arm26.simulate(model, us[1],
            duration=0.4), arm26.simulate(model, us[2])]


@pytest.fixture(scope="module", params=["viewing", "exact"])
def simulated(tmp_path_factory, model, simulated_trajectories, request):
    """A run of real episodes (muscle_series as parametrised); the summary holds the costs
    computed from the simulator's own trajectories."""
    path = tmp_path_factory.mktemp("sim") / f"sim-{request.param}.mcap"
    trajs = simulated_trajectories
    task = tasks.PointToManifold()
    with RunWriter(path, CONFIG, model, muscle_series=request.param) as w:
        for k, tr in enumerate(trajs):
            terms = costs.terms("jee", tr, task, smoothness="jerk")
            w.write_episode(k, tr, {"J_total": terms["J_total"], "costs": terms,
                                    "costs_je": costs.terms("je", tr, task),
                                    "measures": _measures(model, tr)})
    return path, trajs, task, request.param


def _measures(model, tr) -> dict:
    return analysis.measure(tr, model.upper_arm_length + model.forearm_length,
                            tuple(model.shoulder_xz)).to_dict()


def _close(a, b) -> bool:
    return a == b or abs(a - b) <= 1e-12 * max(abs(a), abs(b))


def test_costs_and_measures_recompute_from_the_stored_trajectory(simulated, model):
    """Every cost term, the task constraint and the movement measures of a read trajectory equal
    the ones recorded from the simulator's trajectory (to 1e-12 relative; in fact exactly)."""
    path, trajs, task, mode = simulated
    run = read_run(path)
    for i, e in enumerate(run.episodes):
        traj = run.trajectory(i)
        assert_stored(trajs[i], traj, mode=mode)
        again = costs.terms("jee", traj, task, smoothness="jerk")
        assert set(again) == set(e["costs"])
        assert all(_close(again[k], e["costs"][k]) for k in again), (again, e["costs"])
        assert again == e["costs"]                          # bit for bit, as it happens
        again = costs.terms("je", traj, task)
        assert all(_close(again[k], e["costs_je"][k]) for k in again)
        for name in costs.BUILTIN:                          # every built-in J_opt
            assert _close(costs.j_opt(name, traj), costs.j_opt(name, trajs[i])), name
        m = _measures(model, traj)
        assert m == e["measures"]


def test_full_resolution_by_resimulation(simulated, model):
    """full=True re-simulates from the embedded model, the logged u and settings: bit for bit a
    fresh simulation, every array at every sample (checked against the stored arrays: in a
    "viewing" file the muscle arrays to their precision)."""
    path, trajs, _, mode = simulated
    run = read_run(path)
    for i in range(len(run)):
        full = run.trajectory(i, full=True)
        assert_same(full, trajs[i])
        assert full.act.shape[0] == full.n
        fresh = arm26.simulate(run.model(), run.episodes[i]["u"], duration=trajs[i].duration)
        assert_same(full, fresh)
        diffs = array_differences(run.trajectory(i), full)
        assert {k for k, (_, p) in diffs.items() if p} == (
            {"gamma", "act", "l_ce", "f_mtu"} if mode == "viewing" else set())
        assert all(d <= p * (1 + 1e-9) if p else d == 0.0 for d, p in diffs.values())


@pytest.mark.parametrize("mode", ["viewing", "exact"])
def test_full_resolution_detects_tampering(tmp_path, model, mode):
    tr = arm26.simulate(model, np.full(model.n_muscles, 0.35), duration=0.3)

    def record(name, change) -> Path:
        t = Trajectory(**{f: (getattr(tr, f).copy() if isinstance(getattr(tr, f), np.ndarray)
                              else getattr(tr, f)) for f in tr.__dataclass_fields__})
        change(t)
        path = tmp_path / f"{name}.mcap"
        with RunWriter(path, CONFIG, model, muscle_series=mode) as w:
            w.write_episode(0, t, {"J_total": 0.0})
        return path

    def nudge(field, row, col=0, by=1e-6):
        return lambda t: getattr(t, field).__setitem__((row, col), getattr(t, field)[row, col]
                                                       + by)

    assert_same(read_run(record("clean", lambda t: None)).trajectory(0, full=True), tr)
    cases = [("q", nudge("q", 40), "q"), ("tau", nudge("tau", 3, 1), "tau"),
             ("hand", nudge("hand", 60, 1, 1e-8), "hand"),
             ("f_mtu", nudge("f_mtu", 10, 2, 0.2), "f_mtu"),    # row 10: on the 100 Hz grid
             # the logged u one bit off: re-simulated from it, the movement differs
             ("u", lambda t: t.u.view(np.int64).__setitem__(0, t.u.view(np.int64)[0] ^ 1 << 40),
              "")]
    if mode == "exact":
        cases += [("f_mtu_small", nudge("f_mtu", 10, 2), "f_mtu"),
                  ("v_ce", nudge("v_ce", 10, 2), "v_ce")]
    for name, change, where in cases:
        run = read_run(record(name, change))
        with pytest.raises(RecordingError, match=rf"{name}\.mcap: episode 0: .* in {where}"):
            run.trajectory(0, full=True)
    # a muscle sample between the 100 Hz rows is not stored: nothing to detect; in a "viewing"
    # file neither is a change below the viewing precision, nor one of v_ce or l_mtu
    read_run(record("off_grid", nudge("f_mtu", 7, 2))).trajectory(0, full=True)
    if mode == "viewing":
        for name, change in [("below", nudge("f_mtu", 10, 2, 0.01)), ("v_ce", nudge("v_ce", 10)),
                             ("l_mtu", nudge("l_mtu", 10))]:
            read_run(record(name, change)).trajectory(0, full=True)
    run = read_run(record("tol", nudge("q", 40, 0, 1e-10)))
    run.trajectory(0, full=True)
    with pytest.raises(RecordingError, match="in q"):
        run.trajectory(0, full=True, tolerance=1e-11)


def test_compare_trajectories(model):
    a = synthetic(model, 3, n=50)
    a.q[-1] = np.nan
    b = Trajectory(**{f: (getattr(a, f).copy() if isinstance(getattr(a, f), np.ndarray)
                          else getattr(a, f)) for f in a.__dataclass_fields__})
    assert compare_trajectories(a, b) == (0.0, "")              # NaN equals NaN
    b.q[-1, 0] = 1.0
    assert compare_trajectories(a, b) == (math.inf, "q")
    stored = decode_trajectory(encode_trajectory(a, 0, predict.constants(model)))
    assert compare_trajectories(stored, a)[0] == 0.0            # muscles at the stored rows
    b = synthetic(model, 3, n=51)
    assert compare_trajectories(stored, b)[1].startswith("n (50 vs 51")
    b = synthetic(model, 3, n=50, status="not_settled")
    assert compare_trajectories(stored, b)[1].startswith("status")
    # muscle arrays stored to a precision: differences within it do not count, NaN (a sample
    # not stored) is not compared, an array not recorded (None) is left out
    view = decode_trajectory(encode_trajectory(a, 0, None, muscle_series="viewing"))
    assert np.isnan(view.v_ce).all() and view.meta["muscle_precision"] == VIEW_PRECISION
    view.gamma[2] = np.nan
    assert compare_trajectories(view, a) == (0.0, "")
    view.act[:] = a.act[::5] + 4e-6
    view.f_mtu[:] = a.f_mtu[::5] - 0.04
    diffs = array_differences(view, a)
    assert "v_ce" not in diffs and "l_mtu" not in diffs
    assert diffs["act"][0] == pytest.approx(4e-6) and diffs["act"][1] == 5e-6
    assert compare_trajectories(view, a) == (0.0, "")
    view.act[3, 1] += 1e-3
    worst, where = compare_trajectories(view, a)
    assert where == "act" and worst == pytest.approx(1e-3 + 4e-6 - 5e-6, rel=1e-6)


#: Measured on these free-duration episodes (random u, seed 5: 8 episodes of 3.7 s on average),
#: format arm26.run/5, integrator defaults of 2026-12-17 (rtol 1e-7, largest step 20 ms):
#: 72.8 kB per episode with muscle_series "viewing" (the default), 129.4 kB with "exact"
#: (rtol 1e-6 / 5 ms steps: 60.1 and 117.8 kB; the longer steps leave the dense output's q and
#: qd a few more bits away from the codec's quadrature prediction, docs/recording.md).
BYTES_PER_EPISODE = {"viewing": 76_000, "exact": 134_000}
#: ... per second of movement: 19.6 kB ("viewing"; 16.2 kB before).
BYTES_PER_SECOND = 20_500


def test_bytes_per_episode(tmp_path, model):
    """Free-duration episodes from random stimulations: the file grows by less than
    BYTES_PER_EPISODE per episode (610 of them within the 60 MB target with the default
    muscle_series "viewing") and BYTES_PER_SECOND per second of movement."""
    rng = np.random.default_rng(5)
    trajs = [arm26.simulate(model, u) for u in rng.uniform(0.0, 1.0, size=(8, model.n_muscles))]
    seconds = sum(t.duration or float(t.t[-1]) for t in trajs)
    for mode in ("viewing", "exact"):
        empty = tmp_path / f"empty-{mode}.mcap"
        with RunWriter(empty, CONFIG, model, muscle_series=mode):
            pass
        path = tmp_path / f"size-{mode}.mcap"
        with RunWriter(path, CONFIG, model, muscle_series=mode) as w:
            for k, tr in enumerate(trajs):
                w.write_episode(k, tr, {"J_total": float(k)})
        grown = path.stat().st_size - empty.stat().st_size
        assert grown / len(trajs) < BYTES_PER_EPISODE[mode], mode
        if mode == "viewing":
            assert grown / seconds < BYTES_PER_SECOND
            assert 610 * grown / len(trajs) + empty.stat().st_size <= 60e6
