"""The edge under an adversarial run (issue 16), with real ``python -m edge`` processes over a
real Zenoh router, real damaged files and real floods.

Figures measured by these tests and by tests/test_journal.py, tests/test_edge_storage.py,
tests/test_edge_executor.py, tests/test_protocol.py and tests/test_fuzz_zenoh.py, on a shared
2-core machine.  ``held``: attempts the edge withstood now; ``before``: on main 756ebc6, the
same tests (measured once; a test stops at its first failure).

| case                                                      | attempts | held | before       |
|-----------------------------------------------------------|----------|------|--------------|
| one flipped bit in the length of frame 1 (13 readings)    | 32       | 32   | 13 (19 cut   |
|                                                           |          |      | to 46 B)     |
| bit flip in magic/length/CRC/payload of 5 frames          | 20       | 20   | 15           |
| length past EOF with a valid frame after it               | 1        | 1    | 0 (cut)      |
| garbage (4000 random bytes) in place of the journal       | 1        | 1    | 0 (emptied)  |
| damaged tail: last record / cut at boundary / last 3 gone | 3        | 3    | 0 (re-read)  |
| missing / empty / garbage journal beside a protocol log   | 3        | 3    | 0 (started)  |
| full tmpfs at the accepted / started / answer record      | 3        | 3    | 0 (silent)   |
| full tmpfs, real edge over Zenoh (storage_error, then 1   | 1        | 1    | 0 (stalled)  |
| reading under the same id, no resend)                     |          |      |              |
| 10 MB random payloads: protocol log after, KB             | 20       | 5.0  | 200,020      |
| off-field requests, new ids, executor: journal growth, B  | 10,000   | 0    | 2,587,398    |
| off-field flood, live edge: journal growth beyond the     | 6,000    | 7-9  | 1,661,526    |
| mission's own 5 readings, B                               |          |      |              |
| same flood: mission latency max, s (calm: 0.013-0.027)    | 5        | 0.03-0.18 | 7.48    |
| same flood: edge RSS growth, MB                           | 6,000    | 14-17 | 15          |
| II_FLOOD_N=30000: flood requests answered (the rest       | 30,000   | 14.7k-16.0k | -     |
| dropped at the full other inbox); RSS +25-34 MB; mission  |          |      |              |
| latency max 0.15-1.14 s; journal growth 8-9 B             |          |      |              |
| duplicate map keys (hypothesis, plus one nested)          | 300 + 1  | all  | 0 (last won) |
| out-of-range time/value/joints/motors (list + hypothesis) | 13 + 300 | all  | 0 (accepted) |
| a request id reused by another mission / motion           | 52       | 52   | 0 (replayed) |
| fuzzing a live mission, now also with duplicate keys,     | 2,824 in | all  | failed (dup  |
| time 1e308 and its ids reused by mission "intruder"       | 68 rounds|      | key taken)   |

The flood figures of the last run are in :data:`FLOOD_FIGURES` (printed with ``-s``);
``II_FLOOD_N`` sets the flood size (default 6000; above 10,000 an inbox fills and the rest is
dropped, which the test then allows).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from test_edge_zenoh import (  # noqa: F401 - fixtures
    REPO,
    EdgeProcess,
    config,
    edges,
    ground_factory,
    router,
)

from edge.journal import HEADER, read_records
from protocol.keys import keys
from protocol.messages import (
    MeasureRequest,
    MissionStart,
    Reading,
    Reason,
    decode,
    encode,
)

pytestmark = pytest.mark.slow

FLOOD_FIGURES: dict[str, float] = {}
"""Figures of the last flood run (bytes, seconds, counts), printed by the tests."""


# --------------------------------------------------------------------------- helpers


def log_records(path: Path) -> list[tuple[str, bytes]]:
    """(topic, data) of every message of an MCAP protocol log, finished or cut short."""
    topic_of: dict[int, str] = {}
    out: list[tuple[str, bytes]] = []
    with path.open("rb") as f:
        try:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Channel):
                    topic_of[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    out.append((topic_of[rec.channel_id], rec.data))
        except EndOfFile:
            pass
    return out


def readings_sent(journal: Path, instrument: str) -> dict[str, int]:
    """Request id -> readings taken (sent with ``replay`` false) in every protocol log of the
    journal (``<journal>.mcap``, ``<journal>.<n>.mcap``)."""
    topic = f"/protocol/edge/sent/{keys(instrument).data_reading}"
    counts: dict[str, int] = {}
    for path in sorted(journal.parent.glob(journal.name + "*.mcap")):
        for t, data in log_records(path):
            if t == topic:
                msg = decode(data)
                if not msg.replay:
                    counts[msg.request_id] = counts.get(msg.request_id, 0) + 1
    return counts


def frame_offsets(data: bytes) -> list[int]:
    offsets, pos = [], 0
    while pos + HEADER.size <= len(data):
        offsets.append(pos)
        pos += HEADER.size + int.from_bytes(data[pos + 2 : pos + 6], "little")
    return offsets


def damage(path: Path, case: str) -> None:
    data = bytearray(path.read_bytes())
    offsets = frame_offsets(bytes(data))
    if case == "last record damaged":
        data[offsets[-1] + HEADER.size + 5] ^= 0x10
    elif case == "cut at a record boundary":
        del data[offsets[-1] :]
    elif case == "last 3 records removed":
        del data[offsets[-3] :]
    else:  # pragma: no cover
        raise AssertionError(case)
    path.write_bytes(bytes(data))


def run_edge(router_endpoint: str, instrument: str, journal: Path, *extra: str,
             timeout: float = 30.0) -> subprocess.CompletedProcess:
    """``python -m edge`` expected to refuse to start: returns its result."""
    return subprocess.run(
        [sys.executable, "-m", "edge", "--connect", router_endpoint, "--instrument", instrument,
         "--journal", str(journal), *extra],
        cwd=REPO, capture_output=True, text=True, timeout=timeout,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


# --------------------------------------------------------------------------- damaged tails

CASES = ["last record damaged", "cut at a record boundary", "last 3 records removed"]


def test_a_damaged_journal_tail_never_makes_the_edge_read_again(
    router, edges, ground_factory, tmp_path  # noqa: F811
) -> None:
    """Issue 16 item 2: after each of the three damages, the restarted edge answers every
    request it had answered from what it published (its protocol log), never with a second
    reading; the journal holds each reading once again."""
    k = keys("zt-tail")
    g = ground_factory(k)
    first = tmp_path / "first" / "edge.journal"
    first.parent.mkdir()
    edge = EdgeProcess(router, k.instrument, first)
    edges.append(edge)
    g.wait(lambda: g.edge_alive())
    reqs = [MeasureRequest(mission="mt", request_id=f"mt.r{i}", x=3.0 + 3 * i, y=10.0 + i)
            for i in range(4)]
    for req in reqs:
        g.send("measure", encode(req))
        g.reading(req.request_id)
    assert edge.stop() == 0
    values = {m.request_id: m.value for m in g.readings}

    for case in CASES:
        d = tmp_path / case.replace(" ", "-")
        d.mkdir()
        journal = d / "edge.journal"
        journal.write_bytes(first.read_bytes())
        (d / "edge.journal.mcap").write_bytes(Path(f"{first}.mcap").read_bytes())
        damage(journal, case)
        edge = EdgeProcess(router, k.instrument, journal)
        edges.append(edge)
        n0 = len(g.readings)
        deadline = time.monotonic() + 60.0
        while True:  # the ground retries every id until answered (e.g. a resumed mission);
            # a put before the new edge's subscriber has reached the router is lost
            got = {m.request_id for m in g.readings[n0:]}
            if got >= set(values) or time.monotonic() > deadline:
                break
            for req in reqs:
                if req.request_id not in got:
                    g.send("measure", encode(req))
            try:
                g.wait(lambda: {m.request_id for m in g.readings[n0:]} >= set(values),  # noqa: B023
                       timeout=2.0)
            except AssertionError:
                pass
        time.sleep(0.3)  # a second, fresh reading would arrive by now
        again = g.readings[n0:]
        assert {m.request_id for m in again} == set(values), case
        assert all(m.replay and m.value == values[m.request_id] for m in again), case
        assert edge.stop() == 0
        assert readings_sent(journal, k.instrument) == dict.fromkeys(values, 1), case
        answers = [r for r in read_records(journal) if r["t"] == "answer"]
        assert sorted(r["rid"] for r in answers) == sorted(values), case
        assert "recovered" in edge.log.read_text(), case


def test_an_empty_missing_or_garbage_journal_beside_a_protocol_log_is_refused(
    router, edges, ground_factory, tmp_path  # noqa: F811
) -> None:
    k = keys("zt-fresh")
    g = ground_factory(k)
    journal = tmp_path / "edge.journal"
    edge = EdgeProcess(router, k.instrument, journal)
    edges.append(edge)
    g.wait(lambda: g.edge_alive())
    g.send("measure", encode(MeasureRequest(mission="mf", request_id="mf.r0", x=5.0, y=5.0)))
    g.reading("mf.r0")
    assert edge.stop() == 0
    kept = journal.read_bytes()

    for case, content in (("empty", b""), ("missing", None), ("garbage", os.urandom(4000))):
        if content is None:
            journal.unlink()
        else:
            journal.write_bytes(content)
        res = run_edge(router, k.instrument, journal)
        lines = res.stderr.strip().splitlines()
        assert res.returncode != 0 and "edge ready" not in res.stdout, case
        assert len(lines) == 1 and "--new-journal" in lines[0], (case, res.stderr)
        assert (journal.read_bytes() if journal.exists() else None) == content, case
        if case == "garbage":
            assert "byte 0" in lines[0]
    # the operator's explicit choice: a new journal (the old protocol logs stay as they are)
    journal.write_bytes(b"")
    edge = EdgeProcess(router, k.instrument, journal, "--new-journal")
    edges.append(edge)
    assert edge.stop() == 0
    edge = EdgeProcess(router, k.instrument, journal)  # acknowledged: no longer refused
    edges.append(edge)
    assert edge.stop() == 0
    assert kept  # the original journal existed and had records


# --------------------------------------------------------------------------- volume


def test_oversized_payloads_are_logged_as_size_and_hash(
    router, edges, ground_factory, tmp_path  # noqa: F811
) -> None:
    """Issue 16 item 4: twenty 10 MB payloads grow the edge's protocol log by < 100 KB; each
    is logged as its size and sha256, and rejected ``oversize``."""
    k = keys("zt-big")
    g = ground_factory(k)
    journal = tmp_path / "edge.journal"
    edge = EdgeProcess(router, k.instrument, journal)
    edges.append(edge)
    g.wait(lambda: g.edge_alive())
    g.wait(lambda: g.statuses)
    blobs = [os.urandom(10_000_000) for _ in range(20)]  # incompressible
    for b in blobs:
        g.send("measure", b)
    g.wait(lambda: sum(m.reason == Reason.OVERSIZE for m in g.rejections) >= 20, timeout=60)
    g.send("measure", encode(MeasureRequest(mission="mb", request_id="mb.r0", x=5.0, y=5.0)))
    g.reading("mb.r0")
    assert edge.stop() == 0
    log = Path(f"{journal}.mcap")
    size = log.stat().st_size
    FLOOD_FIGURES["oversize_log_bytes"] = size
    print(f"20 x 10 MB payloads: edge protocol log {size / 1000:.1f} KB")
    assert size < 100_000
    import msgpack

    noted = [msgpack.unpackb(d) for t, d in log_records(log) if "/oversize/" in t]
    assert [(n["size"], n["sha256"]) for n in noted] == [
        (len(b), hashlib.sha256(b).hexdigest()) for b in blobs
    ]


def _latencies(g, mission: str, start: int, n: int, timeout: float) -> list[float]:
    out = []
    for i in range(start, start + n):
        rid = f"{mission}.r{i}"
        t0 = time.monotonic()
        g.send("measure", encode(MeasureRequest(mission=mission, request_id=rid,
                                                x=2.0 + i % 15, y=3.0 + i % 20)))
        g.reading(rid, timeout=timeout)
        out.append(time.monotonic() - t0)
    return out


def test_a_flood_from_elsewhere_neither_grows_the_journal_nor_delays_the_mission(
    router, edges, ground_factory, tmp_path  # noqa: F811
) -> None:
    """Issue 16 item 5: 6,000 off-field requests with new ids from another client, bounded in
    time, while the mission's ground asks for readings: the journal gets no record of them, the
    edge's memory stays bounded, and the mission's requests are answered about as fast as
    without the flood."""
    n_flood = int(os.environ.get("II_FLOOD_N", "6000"))
    k = keys("zt-flood")
    g = ground_factory(k)
    journal = tmp_path / "edge.journal"
    edge = EdgeProcess(router, k.instrument, journal)
    edges.append(edge)
    g.wait(lambda: g.edge_alive())
    g.send("mission", encode(MissionStart(mission="real", request_id="real.start")))
    g.wait(lambda: g.statuses and g.statuses[-1].mission == "real")
    header = journal.stat().st_size
    calm = _latencies(g, "real", 0, 5, 15.0)
    size0 = journal.stat().st_size
    per_reading = (size0 - header) / 5  # accepted + started + answer records of one reading
    rss0 = rss_kib(edge.proc.pid)

    fs = zenoh.open(config("client", connect=router))
    pub = fs.declare_publisher(k.cmd_measure, congestion_control=zenoh.CongestionControl.BLOCK)
    done = threading.Event()

    def flood() -> None:
        for i in range(n_flood):
            pub.put(encode(MeasureRequest(mission="elsewhere", request_id=f"f.{i}",
                                          x=500.0 + i, y=-3.0)))
        done.set()

    t = threading.Thread(target=flood, daemon=True)
    try:
        t0 = time.monotonic()
        t.start()
        time.sleep(0.05)
        busy = _latencies(g, "real", 5, 5, 30.0)
        assert done.wait(60), "the flood did not end"
        flood_s = time.monotonic() - t0
        heard, deadline = -1, time.monotonic() + 60
        while time.monotonic() < deadline:  # until the edge has answered all it kept
            time.sleep(0.5)
            now = sum(m.reason == Reason.OFF_FIELD for m in g.rejections)
            if now == heard and (now >= n_flood or n_flood > 10_000):
                break
            heard = now
        served_s = time.monotonic() - t0
        rss1 = rss_kib(edge.proc.pid)
    finally:
        done.wait(60)
        t.join(10)
        pub.undeclare()
        fs.close()
    growth = journal.stat().st_size - size0 - 5 * per_reading  # beyond the mission's readings
    flood_records = [r for r in read_records(journal) if str(r.get("rid", "")).startswith("f.")]
    FLOOD_FIGURES.update(
        flood_requests=n_flood, flood_send_s=flood_s, flood_served_s=served_s,
        flood_answered=heard, journal_growth_bytes=growth, rss_growth_kib=rss1 - rss0,
        calm_latency_max_s=max(calm), flood_latency_max_s=max(busy),
    )
    print("flood figures:", {k: round(v, 3) for k, v in FLOOD_FIGURES.items()})
    assert flood_records == []
    assert heard == n_flood or n_flood > 10_000  # more than an inbox holds: the rest dropped
    assert growth <= 5 * 4  # a few bytes: the sequence numbers in the answers grew longer
    assert rss1 - rss0 < 40_000  # KiB
    assert max(busy) < max(1.0, 5 * max(calm)), (calm, busy)
    readings = [m for m in g.readings if isinstance(m, Reading) and m.mission == "real"]
    assert len(readings) == 10 and not any(m.replay for m in readings)
    assert edge.stop() == 0
