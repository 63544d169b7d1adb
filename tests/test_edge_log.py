"""The edge's MCAP protocol log, written by a real ``python -m edge`` over a real router.

Every command the ground sent (a malformed one too) is in the log as received, byte for byte;
every Reading the edge sent is there as sent and equals the journal's answer; after SIGKILL the
readings sent before the kill are still readable from the file's completed chunks.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from test_edge_zenoh import EdgeProcess, edges, ground_factory, router  # noqa: F401 - fixtures

from edge.journal import read_records
from protocol.keys import keys
from protocol.messages import MeasureBatch, MeasureRequest, Reason, Target, decode, encode

pytestmark = pytest.mark.slow


def journal_readings(path: Path) -> list[bytes]:
    return [r["msg"] for r in read_records(path) if r["t"] == "answer" and r["kind"] == "reading"]


def send_some(g, tag: str) -> list[bytes]:
    """Two requests, a batch of two and a malformed payload; returns the bytes sent."""
    sent = [
        encode(MeasureRequest(mission=tag, request_id=f"{tag}a", x=12.0, y=17.0)),
        b"\x00\xffnot msgpack",
        encode(MeasureRequest(mission=tag, request_id=f"{tag}b", x=4.0, y=6.0)),
        encode(
            MeasureBatch(
                mission=tag,
                points=(
                    Target(request_id=f"{tag}c", x=2.0, y=5.0),
                    Target(request_id=f"{tag}d", x=6.0, y=10.0),
                ),
            )
        ),
    ]
    g.wait(lambda: g.edge_alive())
    g.wait(lambda: g.statuses)
    for payload in sent:
        g.send("measure", payload)
    g.rejection(lambda m: m.reason == Reason.MALFORMED and m.request_id == "")
    g.reading(f"{tag}d")
    return sent


def test_edge_log_after_sigterm(router, edges, ground_factory, tmp_path) -> None:  # noqa: F811
    g = ground_factory(k := keys("zt-log"))
    journal = tmp_path / "edge.journal"
    edge = EdgeProcess(router, k.instrument, journal)
    edges.append(edge)
    sent = send_some(g, "m")
    assert edge.stop() == 0

    path = Path(f"{journal}.mcap")
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None  # finished properly: footer and summary
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        msgs = [(ch.topic, m) for _, ch, m in reader.iter_messages(log_time_order=False)]
    assert meta["edge"]["instrument"] == "zt-log" and meta["edge"]["software_version"]

    received = [m.data for t, m in msgs if t == f"/protocol/edge/received/{k.cmd_measure}"]
    assert received == sent  # byte for byte, the malformed one included, in order

    readings = [m for t, m in msgs if t == f"/protocol/edge/sent/{k.data_reading}"]
    assert [m.data for m in readings] == journal_readings(journal)
    assert [decode(m.data).request_id for m in readings] == ["ma", "mb", "mc", "md"]
    for m in readings:  # MCAP sequence / publish time are the message's own
        msg = decode(m.data)
        assert m.sequence == msg.seq and m.publish_time == round(msg.time * 1e9)
    assert sorted(m.data for m in readings) == sorted(encode(r) for r in g.readings)
    rejections = [m for t, m in msgs if t == f"/protocol/edge/sent/{k.data_rejection}"]
    assert [decode(m.data).reason for m in rejections] == [Reason.MALFORMED]
    assert any(t == f"/protocol/edge/sent/{k.status}" for t, _ in msgs)


def test_edge_log_after_sigkill(router, edges, ground_factory, tmp_path) -> None:  # noqa: F811
    g = ground_factory(k := keys("zt-logkill"))
    journal = tmp_path / "edge.journal"
    log = tmp_path / "edge-log.mcap"
    edge = EdgeProcess(router, k.instrument, journal, "--log", str(log))
    edges.append(edge)
    send_some(g, "k")
    edge.kill()

    # no footer or summary: read the completed chunks record by record
    topic_of: dict[int, str] = {}
    readings: list[bytes] = []
    with log.open("rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Channel):
                    topic_of[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    if topic_of[rec.channel_id] == f"/protocol/edge/sent/{k.data_reading}":
                        readings.append(rec.data)
        except EndOfFile:  # the file ends where the kill cut it (after the last chunk)
            pass
    assert readings == journal_readings(journal)
    assert [decode(r).request_id for r in readings] == ["ka", "kb", "kc", "kd"]
