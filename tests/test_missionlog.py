"""MCAP mission logs: round trip through the standard ``mcap`` reader, crash safety, recovery.

Real MCAP files and real processes (SIGKILL), no mocks.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk

from ground import records
from ground.logs.codec import compare_records, plain, unpack
from ground.logs.reader import iter_topic, load_mission, read_readings, scan, upgrade_record
from ground.logs.recover import recover
from ground.logs.writer import MissionLogWriter
from ground.records import TOPIC_READING, TOPIC_STEP
from ground.views import display
from ground.views.display import FoxgloveChannels
from protocol import messages as pm

ROOT = Path(__file__).resolve().parent.parent
SCENE = {"shape": "circle", "params": {"x0": 12.0, "y0": 17.0, "r": 4.0},
         "d_white": 1.0, "d_black": 0.0, "sigma": 0.1}
CONFIG = {"model": "circle", "seed": 7, "levels": {"d_white": 1.0, "d_black": 0.0, "sigma": 0.1},
          "field": {"x": [0.0, 20.0], "y": [0.0, 30.0]}, "tolerance_cm": 0.25,
          "max_measurements": 30, "n_live": 100, "mission_id": "m-test"}


def synthetic_step(n: int, rng: np.random.Generator, stop: bool = False) -> dict:
    """A step with the fields of ground.mission.loop.Step (random numbers)."""
    ox, oy = rng.random(2)
    gx, gy = np.meshgrid(np.arange(ox, 20, 1.0), np.arange(oy, 30, 1.0))
    cx, cy = gx.ravel(), gy.ravel()
    ent = rng.random(cx.size)
    return {
        "n": n, "model": "circle", "names": ["x0", "y0", "r"], "units": ["cm", "cm", "cm"],
        "mean": rng.random(3) * 10, "sd": rng.random(3), "lo95": rng.random(3),
        "hi95": rng.random(3),
        "models": {"circle": {"log_evidence": -n * 1.5, "log_evidence_err": 0.1}},
        "hypotheses": rng.random((150, 3)) * [20, 30, 5],
        "candidates_x": cx, "candidates_y": cy, "entropy": ent, "information": ent,
        "n_coarse": cx.size, "chosen": None if stop else (float(cx[0]), float(cy[0])),
        "chosen_information": 0.5, "stop": stop, "converged": stop,
        "stop_reason": "converged" if stop else None, "scoring_source": "rejection",
        "scoring_size": 4000, "inference_s": 0.1, "inquiry_s": 0.05,
    }


def write_synthetic(path: Path, n_readings: int = 12, seed: int = 0) -> list[dict]:
    """Write a synthetic mission (steps, readings, protocol messages); returns the readings."""
    rng = np.random.default_rng(seed)
    w = MissionLogWriter(path, scene=SCENE, channels=[FoxgloveChannels()])
    w.on_start(CONFIG)
    seq = pm.Sequencer("ground/test")
    readings = []
    for n in range(n_readings):
        step = synthetic_step(n, rng)
        w.on_step(step)
        x, y = step["chosen"]
        req = seq.stamp(pm.MeasureRequest(request_id=f"r{n}", x=x, y=y), mission="m-test")
        w.log_protocol("ground", "sent", "ii/lab/cmd/measure", pm.encode(req))
        ans = pm.Reading(request_id=f"r{n}", target_x=x, target_y=y, x=x, y=y,
                         value=float(rng.normal()), joints=(1.0, 2.0, 3.0),
                         motors=(4.0, 5.0, 6.0), move_time=1.0, t_received=1.0, t_read=2.0,
                         seq=n, time=time.time(), sender="edge/lab/x", mission="m-test")
        w.log_protocol("ground", "received", "ii/lab/data/reading", pm.encode(ans))
        meas = {"value": ans.value, "x": x, "y": y, "requested_x": x, "requested_y": y,
                "extras": {"request_id": ans.request_id, "joints": list(ans.joints)}}
        w.on_reading(n + 1, meas)
        readings.append({"n": n + 1, **plain(meas)})
    w.on_step(synthetic_step(n_readings, rng, stop=True))
    w.on_finish({"converged": True, "stop_reason": "converged", "n_measurements": n_readings})
    return readings


def chunk_layout(path: Path) -> tuple[list[int], list[int]]:
    """Byte offset where each chunk ends, and how many readings the file holds up to it."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        reading_cid = next(c.id for c in summary.channels.values() if c.topic == TOPIC_READING)
        chunk_ends, readings_upto = [], []
        total = 0
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset)
            chunk = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
            total += sum(1 for r in breakup_chunk(chunk)
                         if isinstance(r, McapMessage) and r.channel_id == reading_cid)
            chunk_ends.append(ci.chunk_start_offset + ci.chunk_length)
            readings_upto.append(total)
    return chunk_ends, readings_upto


def test_log_reads_back_with_standard_reader(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    readings = write_synthetic(path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes, "complete file has chunk indexes"
        topics = {c.topic: c for c in summary.channels.values()}
        n_msgs = 0
        got_readings = []
        protocol_kinds = []
        for schema, channel, message in reader.iter_messages():
            n_msgs += 1
            if channel.message_encoding == "msgpack":
                obj = msgpack.unpackb(message.data, raw=False, strict_map_key=False)
                if channel.topic == TOPIC_READING:
                    got_readings.append(obj)
                    assert message.sequence == obj["n"]
                if channel.topic.startswith("/protocol/"):
                    msg = pm.decode(message.data)  # byte for byte: the protocol decodes it
                    protocol_kinds.append(msg.kind)
                    assert message.sequence == msg.seq
                    assert message.publish_time == round(msg.time * 1e9)
            elif channel.message_encoding == "protobuf":
                assert schema is not None and schema.encoding == "protobuf"
                assert schema.name.startswith("foxglove.")
                assert schema.data
            else:
                assert channel.message_encoding == "json"
                json.loads(message.data)
            assert message.log_time > 0
        assert n_msgs == summary.statistics.message_count
    assert got_readings == readings
    assert protocol_kinds == ["measure", "reading"] * len(readings)
    for t in ("/mission/config", TOPIC_STEP, TOPIC_READING, "/mission/result",
              records.TOPIC_FIELD, records.TOPIC_TRUTH, records.TOPIC_HYPOTHESES,
              records.TOPIC_ENTROPY, records.TOPIC_READINGS, records.TOPIC_ARM,
              records.TOPIC_JOINTS):
        assert t in topics, t
    assert topics[records.TOPIC_ENTROPY].schema_id
    assert summary.schemas[topics[records.TOPIC_ENTROPY].schema_id].name == "foxglove.Grid"
    log = load_mission(path)
    assert log.complete and log.error is None
    assert log.readings == readings
    assert log.config == CONFIG and log.seed == 7 and log.mission_id == "m-test"
    assert log.scene == SCENE
    assert log.software["intelligent-instrument"]
    assert len(log.steps) == len(readings) + 1
    assert log.result["converged"] is True


def test_steps_round_trip_exactly(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    rng = np.random.default_rng(3)
    steps = [synthetic_step(n, rng) for n in range(3)]
    with MissionLogWriter(path) as w:  # no channels plugged in: no display
        w.on_start(CONFIG)
        for s in steps:
            w.on_step(s)
    log = load_mission(path)
    assert [compare_records(plain(s), r) for s, r in zip(steps, log.steps, strict=True)] == [
        [], [], []]
    assert np.array_equal(np.array(log.steps[1]["hypotheses"]), steps[1]["hypotheses"])
    assert not any(t.startswith("/display") for t in log.channels)


def test_existing_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    path.write_bytes(b"x")
    with pytest.raises(FileExistsError, match="exists"):
        MissionLogWriter(path)


def test_not_mcap_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "junk.mcap"
    path.write_bytes(b"hello world, not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP file"):
        load_mission(path)


@pytest.mark.slow
def test_every_truncation_keeps_every_synced_reading(tmp_path: Path) -> None:
    """Cut the file at many offsets: every reading whose chunk ends before the cut is read back,
    and recovery turns each cut into a complete file the standard reader accepts."""
    path = tmp_path / "m.mcap"
    readings = write_synthetic(path, n_readings=8)
    data = path.read_bytes()
    chunk_ends, readings_upto = chunk_layout(path)
    total = readings_upto[-1]
    assert total == len(readings)
    cut_points = sorted({*chunk_ends, *(e - 1 for e in chunk_ends), *(e + 7 for e in chunk_ends),
                         *np.linspace(30, len(data) - 1, 25).astype(int).tolist()})
    previous = -1
    for cut in cut_points:
        broken = tmp_path / "broken.mcap"
        broken.write_bytes(data[:cut])
        got = read_readings(broken)
        assert got == readings[: len(got)], cut
        # every reading in a chunk that ends before the cut is read back, none after
        expect = max([k for e, k in zip(chunk_ends, readings_upto, strict=True) if e <= cut],
                     default=0)
        assert len(got) == expect, cut
        assert len(got) >= previous
        previous = len(got)
        s = scan(broken)
        assert not s.complete and s.error
        fixed = tmp_path / "fixed.mcap"
        rep = recover(broken, fixed)
        assert rep.readings == len(got)
        with open(fixed, "rb") as f:
            r = make_reader(f)
            summ = r.get_summary()
            assert summ is not None and summ.statistics.message_count == rep.messages
            assert sum(1 for _ in r.iter_messages()) == rep.messages
        assert load_mission(fixed).complete
        assert read_readings(fixed) == got
    assert previous == len(readings)


def test_recover_in_place_and_complete_file_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    readings = write_synthetic(path, n_readings=4)
    before = load_mission(path)
    rep = recover(path, path)  # complete input: rewritten, same content
    assert rep.was_complete and rep.error is None
    after = load_mission(path)
    assert after.complete and after.readings == readings == before.readings
    assert after.channels == before.channels


CHILD = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    sys.path.insert(0, {tests!r})
    from test_missionlog import CONFIG, SCENE, synthetic_step
    from ground.logs.writer import MissionLogWriter

    w = MissionLogWriter({path!r}, scene=SCENE)
    w.on_start(CONFIG)
    rng = np.random.default_rng(0)
    for n in range(10_000):
        step = synthetic_step(n, rng)
        w.on_step(step)
        x, y = step["chosen"]
        value = float(rng.normal())
        w.on_reading(n + 1, {{"value": value, "x": x, "y": y}})
        # on_reading returned: the reading is fsynced; tell the parent
        print(json.dumps({{"n": n + 1, "value": value, "x": x, "y": y}}), flush=True)
        time.sleep(0.02)
    """
)


@pytest.mark.slow
def test_sigkill_mid_write_loses_nothing_synced(tmp_path: Path) -> None:
    """A writer process is SIGKILLed while writing; every reading it reported as written (after
    the fsync) is in the file, and recovery keeps all of them."""
    path = tmp_path / "killed.mcap"
    script = CHILD.format(root=str(ROOT), tests=str(ROOT / "tests"), path=str(path))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    announced = []
    try:
        assert proc.stdout is not None
        while len(announced) < 15:
            line = proc.stdout.readline()
            assert line, "child died early"
            announced.append(json.loads(line))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        # anything it managed to print after our last read also counts
        announced += [json.loads(x) for x in proc.stdout.read().splitlines() if x.strip()]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    log = load_mission(path)
    assert not log.complete
    got = [{k: r[k] for k in ("n", "value", "x", "y")} for r in log.readings]
    assert len(got) >= len(announced)
    assert got[: len(announced)] == announced
    fixed = tmp_path / "fixed.mcap"
    rep = recover(path, fixed)
    assert rep.readings == len(got)
    with open(fixed, "rb") as f:
        n_read = sum(1 for _, ch, _ in make_reader(f).iter_messages() if ch.topic == TOPIC_READING)
    assert n_read == len(got)


def test_resume_continues_the_same_file(tmp_path: Path) -> None:
    """Resume: a truncated log is reopened, steps/readings replayed by the loop are not written
    twice, new ones are appended, and the file ends complete."""
    path = tmp_path / "m.mcap"
    full = tmp_path / "full.mcap"
    readings = write_synthetic(full, n_readings=6)
    # truncate after the 3rd reading's chunk
    data = full.read_bytes()
    ends, upto = chunk_layout(full)
    cut = ends[upto.index(3)] + 100  # 3 readings, then part of the next record
    path.write_bytes(data[:cut])
    w, log = MissionLogWriter.resume(path, channels=[FoxgloveChannels()])
    assert len(log.readings) == 3 and not log.complete
    rng = np.random.default_rng(0)
    w.on_start(CONFIG)  # the loop starts again
    for n in range(6):
        step = synthetic_step(n, rng)
        w.on_step(step)
        r = readings[n]
        w.on_reading(n + 1, {k: v for k, v in r.items() if k != "n"})
        rng.normal()  # keep the same random stream as write_synthetic
    w.on_finish({"converged": True})
    assert w.resume_mismatches == []
    final = load_mission(path)
    assert final.complete
    assert final.readings == readings
    assert [s["n"] for s in final.steps] == list(range(6))
    assert [e["kind"] for e in final.events] == ["resumed", "restart"]
    assert not path.with_name(path.name + ".resume-tmp").exists()
    # the display plug-in goes on where the cut left it: one plot point per reading, none twice
    assert final.channels[records.TOPIC_PLOT_READING][2] == 6
    plot = [json.loads(m.data) for m in _raw_messages(path, records.TOPIC_PLOT_READING)]
    assert [p["n"] for p in plot] == [1, 2, 3, 4, 5, 6]


def test_resume_mismatch_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    readings = write_synthetic(path, n_readings=3)
    w, _ = MissionLogWriter.resume(path)
    w.on_reading(1, {**readings[0], "value": readings[0]["value"] + 1.0})
    assert w.resume_mismatches and "reading 1" in w.resume_mismatches[0]
    w.close()


def test_protocol_topic_validation(tmp_path: Path) -> None:
    with MissionLogWriter(tmp_path / "m.mcap") as w:
        with pytest.raises(ValueError, match="side"):
            w.log_protocol("moon", "sent", "ii/x", b"\x80")
        with pytest.raises(ValueError, match="direction"):
            w.log_protocol("ground", "up", "ii/x", b"\x80")
        w.log_protocol("edge", "received", "ii/x/cmd/measure", b"garbage \xff")  # kept as is
    log = load_mission(tmp_path / "m.mcap")
    assert log.protocol[0]["data"] == b"garbage \xff"
    assert log.protocol[0]["side"] == "edge" and log.protocol[0]["sequence"] == 1


class EdgeBytesSource:
    """A reading source through the real edge executor and journal, in bytes.

    The ground side encodes a MeasureRequest, the edge executor decodes and runs it on the
    simulated arm, journals and publishes the Reading, whose bytes the ground decodes.  Both
    sides' messages go into the mission log byte for byte (no Zenoh: the bytes are handed over
    directly, which is what the log records either way).
    """

    def __init__(self, executor_factory, writer: MissionLogWriter, mission: str) -> None:
        import queue

        from protocol.keys import Keys

        self.keys = Keys("lab")
        self.writer = writer
        self.mission = mission
        self.inbox: queue.Queue[bytes] = queue.Queue()
        self.seq = pm.Sequencer("ground/test")
        self.n = 0
        self.executor = executor_factory(self._edge_publish)

    def _edge_publish(self, msg: pm.Message) -> None:
        data = pm.encode(msg)
        key = {"reading": self.keys.data_reading, "rejection": self.keys.data_rejection}.get(
            msg.KIND, self.keys.status)
        self.writer.log_protocol("edge", "sent", key, data)
        if msg.KIND != "status":
            self.inbox.put(data)

    def measure(self, x_cm: float, y_cm: float):
        from ground.mission.sources import Measurement

        self.n += 1
        rid = f"{self.mission}-{self.n}"
        req = self.seq.stamp(pm.MeasureRequest(request_id=rid, x=x_cm, y=y_cm),
                             mission=self.mission)
        data = pm.encode(req)
        self.writer.log_protocol("ground", "sent", self.keys.cmd_measure, data)
        self.writer.log_protocol("edge", "received", self.keys.cmd_measure, data)
        self.executor.handle("measure", data)
        while True:
            raw = self.inbox.get(timeout=30)
            self.writer.log_protocol("ground", "received", self.keys.data_reading, raw)
            ans = pm.decode(raw)
            if ans.request_id == rid:
                break
        assert isinstance(ans, pm.Reading), ans
        return Measurement(value=ans.value, x=ans.x, y=ans.y,
                           extras={"request_id": rid, "joints": list(ans.joints)})


def test_mission_through_edge_logs_protocol_and_matches_journal(tmp_path: Path) -> None:
    """A real mission whose readings come from the edge executor: the log's readings equal the
    edge journal's, and every logged protocol message decodes, from both sides."""
    from edge.executor import Executor
    from edge.journal import Journal
    from edge.sim_driver import SimDriver
    from ground.mission.config import MissionConfig
    from ground.mission.loop import run_mission
    from ground.mission.sources import simulated_scene
    from ground.science.inquiry import InquiryConfig
    from ground.science.models import Field, Levels

    scene = simulated_scene("circle", [9.0, 12.0, 5.0], Levels(), Field())
    journal = Journal(tmp_path / "edge.journal")
    config = MissionConfig(model="circle", seed=11, n_live=60, max_measurements=6,
                           inquiry=InquiryConfig(spacing_cm=2.0), compare_models=("circle",),
                           mission_id="edge-m1", scene=scene.describe())
    log_path = tmp_path / "m.mcap"
    writer = MissionLogWriter(log_path, scene=scene.describe())
    executors = []

    def factory(publish):
        ex = Executor(SimDriver(scene, seed=11), journal, publish=publish,
                      sequencer=pm.Sequencer("edge/lab/t1"))
        ex.start()
        executors.append(ex)
        return ex

    source = EdgeBytesSource(factory, writer, "edge-m1")
    try:
        result = run_mission(config, source, observers=[writer])
    finally:
        executors[0].stop()
    answers = journal.answers(mission="edge-m1")
    journal.close()
    log = load_mission(log_path)
    assert log.complete and len(log.readings) == result.n_measurements == len(answers) == 6
    for rec, ans in zip(log.readings, answers, strict=True):
        assert rec["extras"]["request_id"] == ans.request_id
        assert (rec["value"], rec["x"], rec["y"]) == (ans.value, ans.x, ans.y)
    by_topic: dict[str, list[pm.Message]] = {}
    for p in log.protocol:
        msg = pm.decode(p["data"])
        assert p["sequence"] == msg.seq % 2**32
        by_topic.setdefault(p["topic"], []).append(msg)
    sent = by_topic["/protocol/ground/sent/ii/lab/cmd/measure"]
    got = [m for m in by_topic["/protocol/ground/received/ii/lab/data/reading"]
           if m.KIND == "reading"]
    assert [m.request_id for m in sent] == [a.request_id for a in answers]
    assert [pm.encode(m) for m in got] == [pm.encode(a) for a in answers]
    assert by_topic["/protocol/edge/received/ii/lab/cmd/measure"] == sent
    assert len(by_topic["/protocol/edge/sent/ii/lab/data/reading"]) == 6


def _pb_fields(buf: bytes) -> dict[int, list]:
    """Minimal protobuf wire-format reader: field number -> list of raw values."""
    out: dict[int, list] = {}
    i = 0

    def varint() -> int:
        nonlocal i
        shift = value = 0
        while True:
            b = buf[i]
            i += 1
            value |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return value

    while i < len(buf):
        key = varint()
        num, wire = key >> 3, key & 7
        if wire == 0:
            v: object = varint()
        elif wire == 1:
            v = buf[i:i + 8]
            i += 8
        elif wire == 2:
            n = varint()
            v = buf[i:i + n]
            i += n
        elif wire == 5:
            v = buf[i:i + 4]
            i += 4
        else:  # pragma: no cover
            raise ValueError(f"wire type {wire}")
        out.setdefault(num, []).append(v)
    return out


def test_entropy_grid_puts_each_candidate_in_its_cell() -> None:
    """The Grid of the entropy map (foxglove.Grid, decoded from its protobuf bytes) holds each
    coarse candidate's entropy in the cell centred on it; holes are NaN."""
    rng = np.random.default_rng(1)
    step = synthetic_step(0, rng)
    keep = np.ones(len(step["candidates_x"]), bool)
    keep[[3, 40, 41]] = False  # unreachable candidates leave holes
    for k in ("candidates_x", "candidates_y", "entropy", "information"):
        step[k] = np.asarray(step[k])[keep]
    step["n_coarse"] = int(keep.sum())
    msgs = display.DisplayState.from_config(CONFIG, SCENE).on_step(plain(step), 1)
    grid = next(m for m in msgs if m.topic == records.TOPIC_ENTROPY)
    assert grid.schema_name == "foxglove.Grid" and grid.message_encoding == "protobuf"
    f = _pb_fields(grid.data)
    # Grid fields: 3 pose, 4 column_count, 5 cell_size, 6 row_stride, 7 cell_stride, 9 data
    def u32(v: object) -> int:  # fixed32 or varint
        return int(np.frombuffer(v, "<u4")[0]) if isinstance(v, bytes) else int(v)

    ncol, row_stride, cell_stride = u32(f[4][0]), u32(f[6][0]), u32(f[7][0])
    assert cell_stride == 4 and row_stride == 4 * ncol
    pose = _pb_fields(f[3][0])
    pos = _pb_fields(pose[1][0])
    ox, oy = (np.frombuffer(pos[k][0], "<f8")[0] if k in pos else 0.0 for k in (1, 2))
    size = _pb_fields(f[5][0])
    dx, dy = (np.frombuffer(size[k][0], "<f8")[0] for k in (1, 2))
    cells = np.frombuffer(f[9][0], "<f4").reshape(-1, ncol)
    cx, cy, e = step["candidates_x"], step["candidates_y"], step["entropy"]
    col = np.floor((cx * display.CM - ox) / dx).astype(int)
    row = np.floor((cy * display.CM - oy) / dy).astype(int)
    assert np.allclose(cells[row, col], e.astype(np.float32))
    assert np.isnan(cells).sum() == cells.size - len(e)
    assert abs(dx - 0.01) < 1e-12 and abs(dy - 0.01) < 1e-12  # 1 cm cells, in metres


# --------------------------------------------------------------------------- records, plug-ins


def _raw_messages(path: Path, topic: str) -> list[McapMessage]:
    """Every MCAP message on ``topic`` (any encoding, bytes as written), in file order."""
    s = scan(path)
    cids = {cid for cid, ch in s.channels.items() if ch.topic == topic}
    return [m for m in s.messages if m.channel_id in cids]


OLD_SCENE = {"model": "circle", "params": {"x0": 12.0, "y0": 17.0, "r": 4.0},
             "d_white": 1.0, "d_black": 0.0, "sigma": 0.1}


def write_old_style(path: Path, n_readings: int = 3) -> list[dict]:
    """A log as a writer before issue 11 left it: steps' evidences spelled ``log_z`` /
    ``log_z_err``, the scene's shape under ``model``; written record by record through the raw
    writer (no upgrade on the way).  Returns the old-style steps."""
    rng = np.random.default_rng(5)
    steps = []
    with MissionLogWriter(path) as w:
        cfg = {**CONFIG, "scene": OLD_SCENE}
        w.write(records.TOPIC_CONFIG, {"mission_id": "m-old", "config": cfg, "software": {},
                                       "started_utc": "2025-01-01T00:00:00+00:00", "argv": [],
                                       "scene": OLD_SCENE, "context": {}})
        for n in range(n_readings + 1):
            step = plain(synthetic_step(n, rng, stop=n == n_readings))
            step["models"] = {"circle": {"log_z": -1.5 * n, "log_z_err": 0.1},
                              "square": {"log_z": -2.0 * n, "log_z_err": 0.2}}
            w.write(TOPIC_STEP, step)
            steps.append(step)
            if n < n_readings:
                w.write(TOPIC_READING, {"n": n + 1, "value": 0.5, "x": 1.0 * n, "y": 2.0})
        w.write(records.TOPIC_RESULT, {"converged": True, "stop_reason": "converged",
                                       "n_measurements": n_readings, "config": cfg})
    return steps


def test_a_log_in_old_spelling_reads_back_in_the_current_one(tmp_path: Path) -> None:
    path = tmp_path / "old.mcap"
    old_steps = write_old_style(path)
    raw = [unpack(m.data) for m in _raw_messages(path, TOPIC_STEP)]
    assert raw[1]["models"]["circle"] == {"log_z": -1.5, "log_z_err": 0.1}  # as written
    log = load_mission(path)
    assert len(log.steps) == len(old_steps) == 4
    for got, old in zip(log.steps, old_steps, strict=True):
        assert got["models"] == {
            name: {"log_evidence": m["log_z"], "log_evidence_err": m["log_z_err"]}
            for name, m in old["models"].items()}
        rest = {k: v for k, v in got.items() if k != "models"}
        assert compare_records(rest, {k: v for k, v in old.items() if k != "models"}) == []
    assert log.scene == {"shape": "circle", **{k: v for k, v in OLD_SCENE.items()
                                               if k != "model"}}
    assert log.config["scene"] == log.scene and log.result["config"]["scene"] == log.scene
    assert [r["models"] for _, r in iter_topic(path, TOPIC_STEP)] == [
        s["models"] for s in log.steps]


def test_a_record_already_current_is_left_as_it_is() -> None:
    step = {"n": 0, "models": {"circle": {"log_evidence": 1.0, "log_evidence_err": 0.1}}}
    assert upgrade_record(TOPIC_STEP, step) is step
    assert upgrade_record(records.TOPIC_CONFIG, {"scene": SCENE, "config": CONFIG}) == {
        "scene": SCENE, "config": CONFIG}
    both = {"models": {"c": {"log_z": 1.0, "log_evidence": 2.0}}}  # the current key wins
    assert upgrade_record(TOPIC_STEP, both)["models"]["c"] == {"log_evidence": 2.0}


def test_the_writer_logs_one_spelling_whatever_it_is_given(tmp_path: Path) -> None:
    """A step handed over in the old spelling (a mission loop before the rename) is logged,
    checked on resume and drawn in the current one."""
    path = tmp_path / "m.mcap"
    rng = np.random.default_rng(2)
    step = synthetic_step(0, rng)
    step["models"] = {"circle": {"log_z": -3.0, "log_z_err": 0.2}}
    with MissionLogWriter(path, scene=OLD_SCENE, channels=[FoxgloveChannels()]) as w:
        w.on_start({**CONFIG, "scene": OLD_SCENE})
        w.on_step(step)
    (m,) = _raw_messages(path, TOPIC_STEP)
    assert unpack(m.data)["models"] == {"circle": {"log_evidence": -3.0,
                                                   "log_evidence_err": 0.2}}
    (c,) = _raw_messages(path, records.TOPIC_CONFIG)
    cfg = unpack(c.data)
    assert cfg["scene"]["shape"] == "circle" and "model" not in cfg["scene"]
    assert cfg["config"]["scene"]["shape"] == "circle"
    (p,) = _raw_messages(path, records.TOPIC_PLOT_POSTERIOR)
    assert json.loads(p.data)["log_evidence"] == {"circle": -3.0}
    w2, log = MissionLogWriter.resume(path)
    w2.on_start({**CONFIG, "scene": OLD_SCENE})
    w2.on_step(step)  # the loop replays it, still in the old spelling: no mismatch
    w2.close()
    assert w2.resume_mismatches == []


def test_foxglove_plug_in_writes_what_the_display_state_makes(tmp_path: Path) -> None:
    """The log's display channels are exactly the messages of :class:`DisplayState` for the
    logged records at their log times (topics, schemas, bytes), as before the plug-in."""
    path = tmp_path / "m.mcap"
    write_synthetic(path, n_readings=4)
    s = scan(path)
    log = load_mission(path)
    state = display.DisplayState.from_config(log.config, log.scene)
    want: list[tuple[str, str, bytes]] = []
    steps, readings = iter(log.steps), iter(log.readings)
    make = None  # the display messages of the last record, at a log time
    for m in s.messages:
        topic = s.channels[m.channel_id].topic
        if topic == records.TOPIC_CONFIG:
            make = state.on_start
        elif topic == TOPIC_STEP:
            make = functools.partial(state.on_step, next(steps))
        elif topic == TOPIC_READING:
            make = functools.partial(state.on_reading, next(readings))
        elif topic in records.DISPLAY_TOPICS and make is not None:
            want += [(d.topic, d.schema_name, d.data) for d in make(m.log_time)]
            make = None
    got = []
    for m in s.messages:
        ch = s.channels[m.channel_id]
        if ch.topic in records.DISPLAY_TOPICS:
            schema = s.schemas[ch.schema_id].name if ch.schema_id else ""
            got.append((ch.topic, schema, m.data))
    assert len(got) == len(want) > 20
    assert got == want


def test_the_logs_package_does_not_import_the_views() -> None:
    """Layers: the logs import neither the views nor anything above them, and the records
    module imports nothing of the project."""
    code = ("import sys, ground.logs.missionlog, ground.logs.replay; "
            "bad = sorted(m for m in sys.modules if m.startswith(('ground.views', "
            "'ground.cli', 'ground.remote', 'ground.bench'))); "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
    code = ("import sys, ground.records; "
            "mine = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('ground', 'edge', 'sim', 'protocol')); "
            "assert mine == ['ground', 'ground.records'], mine")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
