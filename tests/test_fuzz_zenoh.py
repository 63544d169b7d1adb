"""Fuzz the running edge and ground over Zenoh while a mission runs.

A hostile client session publishes, over and over during the mission: garbage bytes, wrong
protocol versions, unknown kinds, huge payloads, NaN and off-field targets, messages of the wrong
kind for a key, over-long batches, replays of the ground's own (old) requests and of the edge's
old readings, forged readings for future request ids with wrong targets, forged rejections of
the pending request, and malformed journal queries; and (issue 16) maps with a key written
twice, times and reading values out of their range (both ways), and the mission's own request
ids reused by another mission.  Each must be rejected and logged, both
processes keep serving, and the mission completes exactly as it does alone.
"""

from __future__ import annotations

import json
import os
import subprocess
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh
from runtimeutil import (
    FAST,
    PYTHON,
    SCENE,
    Proc,
    edge_argv,
    env,
    exactly_once,
    free_endpoint,
    ground_argv,
    processes,
    router_argv,
)

from protocol.keys import keys, request_id
from protocol.messages import (
    MeasureRequest,
    Reading,
    Reason,
    Rejection,
    decode,
    encode,
)
from protocol.session import zenoh_config

pytestmark = pytest.mark.slow

K = keys("sim")
MISSION = "fuzzed"
TOL = ["--tolerance", "0.5"]


def _raw(**fields: object) -> bytes:
    return msgpack.packb(fields, use_bin_type=True)


class Fuzzer:
    """A hostile client: captures the ground's requests and the edge's readings, and throws
    malformed and replayed messages at both."""

    def __init__(self, endpoint: str) -> None:
        self.session = zenoh.open(zenoh_config(mode="client", connect=[endpoint],
                                               connect_timeout=10))
        self.lock = threading.Lock()
        self.requests: list[bytes] = []
        self.mission_requests: list[bytes] = []  # the real mission's own requests (the fuzzer's
        # puts reach its subscriber too, so the last few requests may all be fuzz)
        self.readings: list[bytes] = []
        self.rejections: list[Rejection] = []
        self.replies_err = 0
        self.sent = 0
        self.subs = [
            self.session.declare_subscriber(K.cmd_measure, self._on_request),
            self.session.declare_subscriber(K.data_reading, self._on_reading),
            self.session.declare_subscriber(K.data_rejection, self._on_rejection),
        ]
        self.pubs = {k: self.session.declare_publisher(k) for k in (
            K.cmd_measure, K.cmd_mission, K.cmd_abort, K.data_reading, K.data_rejection,
            K.status)}

    def _on_request(self, s: zenoh.Sample) -> None:
        data = s.payload.to_bytes()
        with self.lock:
            if len(data) < 4096:
                self.requests.append(data)
        try:
            msg = decode(data, MeasureRequest)
        except Exception:
            return
        if msg.mission == MISSION:  # kept, and a forged final rejection of the pending request
            with self.lock:
                self.mission_requests.append(data)
            self.put(K.data_rejection, encode(Rejection(
                mission=MISSION, request_id=msg.request_id, reason=Reason.OFF_FIELD,
                message="forged", sender="edge/sim/forged")))

    def _on_reading(self, s: zenoh.Sample) -> None:
        data = s.payload.to_bytes()
        with self.lock:
            if len(data) < 4096:
                self.readings.append(data)

    def _on_rejection(self, s: zenoh.Sample) -> None:
        try:
            msg = decode(s.payload.to_bytes(), Rejection)
        except Exception:
            return
        with self.lock:
            self.rejections.append(msg)

    def put(self, key: str, payload: bytes) -> None:
        self.pubs[key].put(payload)
        self.sent += 1

    def round(self, n: int) -> None:
        """One round of hostile messages (``n`` varies ids)."""
        good = {"mission": "fz", "seq": n, "sender": "ground/fz", "time": time.time(),
                "request_id": f"fz.{n}", "x": 5.0, "y": 5.0, "motion": "home"}
        for key in (K.cmd_measure, K.cmd_mission, K.cmd_abort):
            self.put(key, b"\x00\xffgarbage" + bytes([n % 256]))
            self.put(key, _raw(v=99, kind="measure", **good))
            self.put(key, _raw(v=1, kind="teleport", **good))
        self.put(K.cmd_measure, os.urandom(300 * 1024))  # huge
        self.put(K.cmd_measure, _raw(v=1, kind="measure", note="x" * (300 * 1024)))
        self.put(K.cmd_measure, _raw(v=1, kind="measure", **{**good, "x": float("nan")}))
        self.put(K.cmd_measure, encode(MeasureRequest(
            mission="fz", request_id=f"fz.off.{n}", x=500.0, y=-3.0, sender="ground/fz")))
        self.put(K.cmd_measure, _raw(v=1, kind="measure_batch", mission="fz", seq=n,
                                     sender="ground/fz", time=time.time(), motion="home",
                                     points=[{"request_id": f"b{i}", "x": 1.0, "y": 1.0}
                                             for i in range(2000)]))
        # strict decoding (issue 16): a key written twice, out-of-range numbers
        p = msgpack.Packer(use_bin_type=True)
        dup = [("v", 1), ("kind", "measure"), *((k, v) for k, v in good.items() if k != "x"),
               ("x", 5.0), ("x", 500.0)]
        dup = [(k, f"fz.dup.{n}" if k == "request_id" else v) for k, v in dup]
        self.put(K.cmd_measure, p.pack_map_header(len(dup))
                 + b"".join(p.pack(k) + p.pack(v) for k, v in dup))
        self.put(K.cmd_measure, _raw(v=1, kind="measure", **{**good, "request_id": f"fz.t.{n}",
                                                             "time": 1e308}))
        with self.lock:
            old_requests = list(self.requests[-3:]) + list(self.mission_requests[-2:])
            old_readings = list(self.readings[-3:])
        for data in old_requests:  # replayed old request ids (same and other targets)
            self.put(K.cmd_measure, data)
            try:
                msg = decode(data, MeasureRequest)
            except Exception:
                continue
            self.put(K.cmd_measure, encode(MeasureRequest(
                mission=msg.mission, request_id=msg.request_id, x=msg.x + 1.0, y=msg.y,
                sender="ground/fz")))
            self.put(K.cmd_measure, encode(MeasureRequest(  # same id and point, other mission
                mission="intruder", request_id=msg.request_id, x=msg.x, y=msg.y,
                sender="ground/fz")))
        for data in old_readings:  # replayed readings reach the ground again
            self.put(K.data_reading, data)
            self.put(K.cmd_measure, data)  # a reading is no command
        # toward the ground: garbage, wrong version, forged future readings with wrong targets
        self.put(K.data_reading, b"\xc1garbage")
        self.put(K.data_reading, _raw(v=2, kind="reading"))
        self.put(K.data_reading, os.urandom(300 * 1024))
        self.put(K.data_rejection, b"\x93\x01\x02")
        self.put(K.status, b"not a status")
        for i in range(n % 20, n % 20 + 3):
            self.put(K.data_reading, encode(Reading(
                mission=MISSION, request_id=f"{MISSION}.r{i:05d}", target_x=19.0, target_y=29.0,
                x=19.0, y=29.0, value=0.5, joints=(0.0, 0.0, 0.0), motors=(0.0, 0.0, 0.0),
                move_time=0.0, t_received=time.time(), t_read=time.time(),
                sender="edge/sim/forged")))
            self.put(K.data_rejection, encode(Rejection(
                mission=MISSION, request_id=f"{MISSION}.r{i:05d}", reason=Reason.MALFORMED,
                message="forged", sender="edge/sim/forged")))
        for bad in ({"value": 1e308}, {"joints": [0.0, 1e9, 0.0]}, {"t_read": -1e308},
                    {"time": 1e300}):  # out-of-range forged readings toward the ground
            forged = Reading(
                mission=MISSION, request_id=request_id(MISSION, n % 20, nonce=""), target_x=1.0,
                target_y=1.0, x=1.0, y=1.0, value=0.5, joints=(0.0, 0.0, 0.0),
                motors=(0.0, 0.0, 0.0), move_time=0.0, t_received=time.time(),
                t_read=time.time(), sender="edge/sim/forged")
            self.put(K.data_reading, msgpack.packb({**msgpack.unpackb(encode(forged)), **bad}))
        # malformed journal queries
        for sel in (K.query_journal + "?nonsense=1", K.query_journal + "?id=" + "x" * 70000,
                    K.query_journal + "?id=a b"):
            try:
                for reply in self.session.get(sel, timeout=2.0):
                    if reply.ok is None:
                        self.replies_err += 1
            except Exception:
                pass

    def close(self) -> None:
        for e in [*self.subs, *self.pubs.values()]:
            e.undeclare()
        self.session.close()


def test_fuzzed_edge_and_ground_keep_serving_and_the_mission_is_unharmed(tmp_path: Path) -> None:
    ref_path = tmp_path / "alone.json"
    subprocess.run([PYTHON, "-m", "ground", "mission", "--inproc", "--no-log", "--quiet",
                    "--scene", SCENE, "--seed", "2", *FAST, *TOL, "--summary", str(ref_path)],
                   check=True, env=env(), cwd=tmp_path, capture_output=True, timeout=300)
    ref = json.loads(ref_path.read_text())
    endpoint = free_endpoint()
    journal = tmp_path / "edge.journal"
    with processes() as procs:
        r = Proc("router", router_argv(endpoint))
        procs.append(r)
        r.wait_for("router ready")
        e = Proc("edge", edge_argv(endpoint, journal, seed=2))
        procs.append(e)
        e.wait_for("edge ready")
        fz = Fuzzer(endpoint)
        stop = threading.Event()
        rounds = [0]

        def fuzz() -> None:
            while not stop.is_set():
                fz.round(rounds[0])
                rounds[0] += 1
                stop.wait(0.05)

        t = threading.Thread(target=fuzz, daemon=True)
        try:  # the fuzzer's session is closed whatever happens (an open one hangs exit)
            t.start()
            time.sleep(0.5)  # the fuzzing is under way before the mission starts
            g = Proc("ground", ground_argv(endpoint, seed=2, extra=[
                *TOL, "--mission-id", MISSION, "--log", str(tmp_path / "m.mcap"),
                "--summary", str(tmp_path / "s.json"), "--stats", str(tmp_path / "st.json"),
                "--log-level", "INFO"]), cwd=tmp_path)
            procs.append(g)
            assert g.wait(300) == 0, g.tail()
            stop.set()
            t.join(30)
            assert rounds[0] >= 3, "the fuzzer barely ran"
            # the edge still serves: a fresh, valid request is answered
            got = threading.Event()
            sub = fz.session.declare_subscriber(
                K.data_reading,
                lambda s: got.set() if b"after.fuzz" in s.payload.to_bytes() else None)
            fz.put(K.cmd_measure, encode(MeasureRequest(
                mission="fz", request_id="after.fuzz", x=10.0, y=10.0, sender="ground/fz")))
            assert got.wait(20), e.tail()
            sub.undeclare()
            reasons = {x.reason for x in fz.rejections}
            assert {Reason.MALFORMED, Reason.BAD_VERSION, Reason.OVERSIZE, Reason.OFF_FIELD,
                    Reason.UNEXPECTED_KIND, Reason.DUPLICATE_CONFLICT} <= reasons, reasons
            malformed = {x.request_id for x in fz.rejections if x.reason == Reason.MALFORMED}
            assert any(r.startswith("fz.dup.") for r in malformed), "duplicate key accepted"
            assert any(r.startswith("fz.t.") for r in malformed), "time 1e308 accepted"
            assert any(x.reason == Reason.DUPLICATE_CONFLICT and x.mission == "intruder"
                       and x.request_id.startswith(MISSION) for x in fz.rejections)
            assert fz.replies_err >= 1
        finally:
            stop.set()
            t.join(30)
            fz.close()
        assert e.alive() and r.alive()
        edge_log = "\n".join(e.err)
        assert "rejecting" in edge_log
        ground_log = "\n".join(g.err)
        # the fuzzer's data messages come from a session that is not the edge's: dropped
        assert "not the edge's" in ground_log
    got_summary = json.loads((tmp_path / "s.json").read_text())
    assert got_summary["n_measurements"] == ref["n_measurements"]
    for a, b in zip(got_summary["measurements"], ref["measurements"], strict=True):
        assert a["x"] == pytest.approx(b["x"], abs=1e-9)
        assert a["value"] == pytest.approx(b["value"], abs=1e-9)
    exactly_once(journal, tmp_path / "m.mcap", MISSION, expected=ref["n_measurements"])
    stats = json.loads((tmp_path / "st.json").read_text())["sim"]
    # every forged data message is dropped as not the edge's before it could count as a
    # duplicate; the edge's own replays (duplicates) depend on whether a retry was needed
    assert stats["not_from_edge"] > 0
    print(f"fuzz: {rounds[0]} rounds, {fz.sent} hostile messages; ground dropped "
          f"{stats['not_from_edge']} not from the edge, refused {stats['rejected']}, ignored "
          f"{stats['duplicates']} duplicates")
