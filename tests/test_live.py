"""--live: every episode streamed to a Foxglove app over the SDK's WebSocket server, the same
channels and messages as the run file (skipped without the optional extra ``arm26[live]``)."""

from __future__ import annotations

import json
import struct
import time

import pytest

import arm26
from arm26.recording import RunWriter, live, read_run

foxglove = pytest.importorskip("foxglove")
client = pytest.importorskip("websockets.sync.client")


def _receive(ws, until: float) -> list:
    out = []
    while time.monotonic() < until:
        try:
            out.append(ws.recv(timeout=0.2))
        except TimeoutError:
            if out:
                break
    return out


def test_live_streams_the_file_channels(tmp_path):
    from test_recording import CONFIG, summary, synthetic

    model = arm26.load_model()
    sink = live.enable(port=0)                     # a free port on localhost
    try:
        w = RunWriter(tmp_path / "live.mcap", CONFIG, model)
        with client.connect(f"ws://127.0.0.1:{sink.port}",
                            subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
            hello = [json.loads(m) for m in _receive(ws, time.monotonic() + 5)
                     if isinstance(m, str)]
            channels = {c["topic"]: c for m in hello if m["op"] == "advertise"
                        for c in m["channels"]}
            assert set(channels) == {"/arm26/run", "/arm26/episode", "/arm26/trajectory",
                                     "/arm26/scene", "/arm26/state", "/tf"}
            assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
            assert channels["/arm26/trajectory"]["encoding"] == "x-arm26-columns"
            subs = {k: channels[t]["id"] for k, t in enumerate(("/arm26/episode",
                                                                "/arm26/state"), start=1)}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": k, "channelId": c} for k, c in subs.items()]}))
            time.sleep(0.5)
            tr = synthetic(model, 0, n=120)
            w.write_episode(0, tr, summary(tr, 0.5))
            got: dict[int, list] = {1: [], 2: []}
            for m in _receive(ws, time.monotonic() + 10):
                if isinstance(m, bytes) and m[0] == 1:
                    sub, stamp = struct.unpack_from("<IQ", m, 1)
                    got[sub].append((stamp, m[13:]))
        w.close()
    finally:
        live.disable()
    from mcap.reader import make_reader
    file = {}
    for t in ("/arm26/episode", "/arm26/state"):
        with open(tmp_path / "live.mcap", "rb") as f:
            file[t] = [(m.log_time, m.data) for _, _, m in make_reader(f).iter_messages(
                topics=[t])]
    assert got[1] == file["/arm26/episode"] and got[2] == file["/arm26/state"]
    assert read_run(tmp_path / "live.mcap").episodes[0]["J_total"] == 0.5
