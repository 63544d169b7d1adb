"""Live Foxglove view: a real ``ii mission --foxglove`` process and a WebSocket client.

The client speaks the Foxglove WebSocket protocol: it connects with the protocol's subprotocol,
reads ``serverInfo`` and ``advertise``, sends ``subscribe`` and decodes binary message-data frames
(opcode 1, subscription id u32, log time u64, payload).  foxglove-sdk 0.30.3's server accepts the
subprotocol ``foxglove.sdk.v1`` (the successor of ``foxglove.websocket.v1``; a client offering only
the old name gets HTTP 400), so the client offers both.
"""

from __future__ import annotations

import asyncio
import json
import re
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import websockets
from runtimeutil import Proc, processes

from ground import records
from ground.logs.reader import load_mission, scan
from ground.views.live import LiveDisplay

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


async def _subscribe_and_collect(url: str, topics: list[str], want_readings: int,
                                 timeout: float = 60.0) -> tuple[dict, dict[str, list]]:
    """Subscribe to ``topics``; return the advertised channels and the payloads received."""
    got: dict[str, list] = {t: [] for t in topics}
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        channels: dict[str, dict] = {}
        sub_topic: dict[int, str] = {}
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            frame = await asyncio.wait_for(ws.recv(), timeout=deadline - time.monotonic())
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        channels[ch["topic"]] = ch
                        if ch["topic"] in topics:
                            sid = len(sub_topic) + 1
                            sub_topic[sid] = ch["topic"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            assert frame[0] == 1, "binary frame must be message data"
            sid, log_time = struct.unpack_from("<IQ", frame, 1)
            assert log_time > 0
            got[sub_topic[sid]].append(frame[13:])
            if len(got[records.TOPIC_PLOT_READING]) >= want_readings:
                return channels, got
    raise AssertionError(f"timed out; received { {t: len(v) for t, v in got.items()} }")


@pytest.mark.slow
def test_ii_mission_foxglove_serves_readings(tmp_path: Path) -> None:
    log_path = tmp_path / "live.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ground", "mission", "--seed", "2", "--max-measurements", "4",
         "--n-live", "60", "--spacing", "2", "--quiet", "--log", str(log_path),
         "--foxglove", "--foxglove-port", "0", "--foxglove-wait", "30"],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    try:
        url = None
        assert proc.stderr is not None
        t0 = time.monotonic()
        while url is None and time.monotonic() - t0 < 60:
            line = proc.stderr.readline()
            assert line, "ii mission exited before serving"
            m = re.search(r"ws://127\.0\.0\.1:\d+", line)
            url = m.group(0) if m else None
        assert url
        topics = [records.TOPIC_PLOT_READING, records.TOPIC_READINGS, records.TOPIC_ENTROPY]
        channels, got = asyncio.run(_subscribe_and_collect(url, topics, want_readings=1))
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert channels[records.TOPIC_READINGS]["schemaName"] == "foxglove.SceneUpdate"
    assert channels[records.TOPIC_READINGS]["encoding"] == "protobuf"
    assert channels[records.TOPIC_ENTROPY]["schemaName"] == "foxglove.Grid"
    first = json.loads(got[records.TOPIC_PLOT_READING][0])
    assert got[records.TOPIC_READINGS], "scene update of the readings arrived"
    # what the viewer saw is what the log holds
    log = load_mission(log_path)
    r = log.readings[first["n"] - 1]
    assert (first["x"], first["y"], first["value"]) == (r["x"], r["y"], r["value"])
    assert f"mission log: {log_path}" in out


def test_live_display_advertises_before_first_reading_and_stops() -> None:
    live = LiveDisplay(port=0, wait_for_subscriber=20)
    readings = [{"value": 0.25 * k, "x": 1.0 + k, "y": 2.0} for k in range(3)]

    def mission() -> None:
        for topic in (records.TOPIC_PLOT_READING, records.TOPIC_HYPOTHESES):
            assert live.wait_subscribed(20, topic)
        live.on_start({"model": "circle", "field": {"x": [0, 20], "y": [0, 30]}})
        for n, r in enumerate(readings, start=1):
            live.on_step({"n": n - 1, "model": "circle", "chosen": [r["x"], r["y"]],
                          "hypotheses": [[10.0, 15.0, 3.0], [9.0, 14.0, 4.0]],
                          "mean": [10.0, 15.0, 3.5]})
            live.on_reading(n, r)

    t = threading.Thread(target=mission)
    t.start()
    try:
        _, got = asyncio.run(_subscribe_and_collect(
            live.url, [records.TOPIC_PLOT_READING, records.TOPIC_HYPOTHESES], want_readings=3))
    finally:
        t.join(timeout=30)
        live.on_finish({})  # stops the server
    assert live.closed
    assert [json.loads(p)["value"] for p in got[records.TOPIC_PLOT_READING]] == [0.0, 0.25, 0.5]
    assert len(got[records.TOPIC_HYPOTHESES]) == 3


async def _late_viewer(url: str, topics: list[str], settle_s: float = 1.5) -> tuple[dict, dict]:
    """Connect, subscribe to ``topics`` as advertised, and collect for ``settle_s``."""
    got: dict[str, list] = {t: [] for t in topics}
    channels: dict[str, dict] = {}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        sub_topic: dict[int, str] = {}
        deadline = time.monotonic() + settle_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=left)
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        channels[ch["topic"]] = ch
                        if ch["topic"] in topics:
                            sid = len(sub_topic) + 1
                            sub_topic[sid] = ch["topic"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                    if subs:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            sid, _t = struct.unpack_from("<IQ", frame, 1)
            got[sub_topic[sid]].append(frame[13:])
    return channels, got


SCENE = {"shape": "circle", "params": {"x0": 12.0, "y0": 17.0, "r": 4.0}}
CONFIG = {"model": "circle", "field": {"x": [0, 20], "y": [0, 30]}}


def test_a_viewer_that_connects_late_gets_the_field_the_truth_and_the_state_at_once() -> None:
    live = LiveDisplay(port=0, scene=SCENE)
    try:
        live.on_start(CONFIG)  # the field and the truth are sent before anyone listens
        live.on_step({"n": 0, "model": "circle", "chosen": [3.0, 4.0],
                      "hypotheses": [[10.0, 15.0, 3.0]], "mean": [10.0, 15.0, 3.0]})
        live.on_reading(1, {"value": 0.9, "x": 3.0, "y": 4.0})
        topics = [records.TOPIC_FIELD, records.TOPIC_TRUTH, records.TOPIC_READINGS,
                  records.TOPIC_PLOT_READING]
        for _viewer in range(2):  # each new viewer gets them
            _, got = asyncio.run(_late_viewer(live.url, topics))
            assert len(got[records.TOPIC_FIELD]) >= 1 and len(got[records.TOPIC_TRUTH]) >= 1
            assert len(got[records.TOPIC_READINGS]) >= 1
            assert got[records.TOPIC_PLOT_READING] == []  # a series is not repeated
    finally:
        live.close()


def test_only_channels_that_are_sent_are_advertised_and_the_plots_carry_a_json_schema() -> None:
    from ground.logs.schemas import PLOT_SCHEMAS, topic_schema

    live = LiveDisplay(port=0)  # no scene, readings without joint angles
    try:
        channels, _ = asyncio.run(_late_viewer(live.url, [], settle_s=0.8))
        assert records.TOPIC_TRUTH not in channels
        assert records.TOPIC_ENTROPY_POINTS not in channels
        assert records.TOPIC_JOINTS not in channels
        assert records.TOPIC_FIELD in channels and records.TOPIC_ENTROPY in channels
        for topic, name in PLOT_SCHEMAS.items():
            ch = channels[topic]
            assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
                "json", name, "jsonschema")
            assert json.loads(ch["schema"]) == topic_schema(topic)
        live.on_start(CONFIG)
        live.on_reading(1, {"value": 0.5, "x": 1.0, "y": 2.0, "extras": {"joints": [1, 2, 3]}})
        channels, _ = asyncio.run(_late_viewer(live.url, [], settle_s=0.8))
        assert records.TOPIC_JOINTS in channels  # advertised once sent
    finally:
        live.close()


def test_the_live_view_lingers_after_the_mission_and_needs_the_sdk_subprotocol() -> None:
    live = LiveDisplay(port=0, linger=1.0)
    live.on_start(CONFIG)
    live.on_finish({})
    assert not live.closed  # still serving a late viewer
    channels, got = asyncio.run(_late_viewer(live.url, [records.TOPIC_FIELD], settle_s=0.5))
    assert got[records.TOPIC_FIELD]
    t0 = time.monotonic()
    live.close()
    assert live.closed and time.monotonic() - t0 >= 1.0

    old = LiveDisplay(port=0)
    try:
        with pytest.raises(websockets.exceptions.InvalidStatus, match="400"):
            asyncio.run(_connect_only(old.url, ["foxglove.websocket.v1"]))
    finally:
        old.close()


async def _connect_only(url: str, subprotocols: list[str]) -> None:
    async with websockets.connect(url, subprotocols=subprotocols):
        pass


def test_the_mission_log_is_complete_while_the_live_view_lingers(tmp_path: Path) -> None:
    """``--foxglove-linger``: the log is finished (footer, summary) and its path printed
    before the view lingers, so it can be opened while a viewer still watches."""
    log_path = tmp_path / "m.mcap"
    with processes() as procs:
        mission = Proc("ii mission", [
            sys.executable, "-m", "ground", "mission", "--inproc", "--seed", "2",
            "--max-measurements", "3", "--n-live", "60", "--confirm-n-live", "0", "--quiet",
            "--log", str(log_path), "--foxglove-port", "0", "--foxglove-linger", "4"])
        procs.append(mission)
        mission.wait_for(r"live view: serving 4 s more", stream="err")
        lingering = mission.alive()
        complete = scan(log_path).complete
        assert mission.wait(60) == 0, mission.tail()
    assert lingering and complete
    assert f"mission log: {log_path}" in mission.out
