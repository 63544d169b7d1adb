"""Whose readings the ground takes: only its edge's, only for ids it issued (issue 16, 6 and 7).

Real Zenoh sessions on loopback: a router session in this process, the edge an
:class:`edge.server.EdgeServer` with a simulated arm on its own client session, the ground a
:class:`ground.remote.runtime.ZenohReadingSource` running a real mission, and the attacker a
third client session -- any local process on the loopback default.  Each attack of the
adversarial run is reproduced, bounded in count and time, and the mission must end exactly as
the same mission does in process without any attacker (same readings, same values, same
result).  The ground identifies its edge by the Zenoh session that holds the edge's
reading-publisher liveliness token and refuses data from every other session; its request ids
carry an HMAC tag keyed with a per-mission nonce.

Adversarial figures of issue 16's ground side (attempts per run; "held": the mission's readings,
values and result are the attacker-free run's -- or, where the edge took the attacker's requests,
every reading answers the ground's own request -- and every forged message was dropped and
counted).  "Before" is main at 756ebc6, the same tests run against it:

======================================  ========  ========================  ======================
case                                    attempts  held (this branch)        before
======================================  ========  ========================  ======================
forged readings racing the edge         200       yes: 0 taken, 200         no: the first reading
(sniffed id and target, plain put,                counted not_from_edge     taken was forged
sender ``edge/sim/forged``)
forged journal replies (catch-up: next  >= 10     yes: 0 taken              (same run)
ids; by id: that id at another point)
pre-sent predictable ids                52        yes: 0 of 7 readings      no: 7 of 7 at the
``<mission>.rNNNNN`` at the attacker's            at that point             attacker's point
point (the edge took all 52)
forged readings for unissued ids, with  20,000    yes: 20,000 counted       no: the early set
a source id of the edge's own session             unissued; early set       grew to 19,496
                                                  peak 0 (bound 8)          (sampled)
same, with the edge's *reading          20,000    yes: 18,326 reached       --
publisher* source id (measured once,              the ground, all
not in the suite)                                 dropped; readings via
                                                  journal queries (<= 8 s)
the edge refuses with                   3         yes: printed once,        no: mission ended
``storage_error`` (test_ground_storage_           reading taken             (exit 1) at the 3rd
error.py)
the ground's log disk fills (320 KiB    1         yes: one line,            no: a traceback
tmpfs; test_ground_disk_full.py)                  --resume finishes
edge A reads B's commands / publishes   10 / 40   yes: 0 / 0                no: 10 of 10 /
B's readings, TLS router                                                    40 of 40
(test_security.py)
======================================  ========  ========================  ======================

Not held on the loopback default, by design (README: it trusts every local process): a local
process that copies the edge's reading-publisher source id into its own samples *and* answers
the pending id before the edge does (a copied source id also confuses the advanced subscriber's
sequence numbers, so the real readings come only through journal queries: slower); or one that
declares a second edge publisher (then the ground takes nothing: a denial of service).  Both are
refused by the router's access control under ``deploy/`` (only instrument A's edge may put on
``ii/A/data/**``; tests/test_security.py).
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from ground.mission.config import MissionConfig
from ground.mission.loop import MissionResult, run_mission
from ground.mission.sources import SceneSource
from ground.remote.runtime import EARLY_WINDOW, ZenohReadingSource
from protocol.keys import keys
from protocol.messages import MeasureRequest, MissionStart, Reading, decode, encode
from protocol.session import zenoh_config

SCENE = "circle:11,16,4.5"
SEED = 1
CONFIG = MissionConfig(max_measurements=7, n_live=60, seed=3, compare_models=("circle",))
K = keys("sim")
FORGED_VALUE = 0.123456789  # what the attacker claims the sensor read


def _scene():  # noqa: ANN202 - sim.scene.Scene
    from sim.scene import Scene, parse_shape

    return Scene(parse_shape(SCENE))


@pytest.fixture(scope="module")
def reference() -> MissionResult:
    """The same mission in process, without Zenoh or attacker."""
    return run_mission(CONFIG, SceneSource(_scene(), seed=SEED))


@pytest.fixture
def router() -> Iterator[str]:
    from runtimeutil import free_endpoint

    endpoint = free_endpoint()
    session = zenoh.open(zenoh_config(mode="router", listen=[endpoint]))
    try:
        yield endpoint
    finally:
        session.close()


class Edge:
    """An EdgeServer with a simulated arm (``time_scale`` wall s per simulated s of motion)."""

    def __init__(self, endpoint: str, journal: Path, time_scale: float = 0.0) -> None:
        from edge.journal import Journal
        from edge.server import EdgeServer
        from edge.sim_driver import SimDriver

        self.session = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
        self.journal = Journal(journal, fsync=False)
        self.driver = SimDriver(_scene(), seed=SEED, time_scale=time_scale)
        self.server = EdgeServer(self.session, K, self.driver, self.journal,
                                 sender=f"edge/sim/{uuid.uuid4().hex[:6]}", heartbeat=0.2)
        self.server.start()

    def close(self) -> None:
        self.server.close()  # closes the session too
        self.driver.close()
        self.journal.close()


class Attacker:
    """A client session on the same router: sniffs the ground's commands, forges data."""

    def __init__(self, endpoint: str) -> None:
        self.session = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
        self.entities: list[object] = []
        self.sent = 0
        self.replies = 0
        self.lock = threading.Lock()

    def forged_reading(self, mission: str, rid: str, x: float, y: float) -> bytes:
        now = time.time()
        return encode(Reading(mission=mission, request_id=rid, target_x=x, target_y=y, x=x,
                              y=y, value=FORGED_VALUE, joints=(0.0, 0.0, 0.0),
                              motors=(0.0, 0.0, 0.0), move_time=0.0, t_received=now,
                              t_read=now, sender="edge/sim/forged", seq=self.sent))

    def close(self) -> None:
        for e in reversed(self.entities):
            e.undeclare()  # type: ignore[attr-defined]
        self.session.close()


def _mission(endpoint: str, mission_id: str, retry_s: float = 1.0) -> tuple[
        MissionResult, ZenohReadingSource]:
    ground = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
    try:
        with ZenohReadingSource(ground, "sim", mission_id, edge_wait_s=10, timeout_s=60,
                                retry_s=retry_s) as source:
            source.begin_mission()
            result = run_mission(CONFIG, source)
        return result, source
    finally:
        ground.close()


def _same_mission(got: MissionResult, ref: MissionResult) -> None:
    assert got.n_measurements == ref.n_measurements
    for a, b in zip(got.measurements, ref.measurements, strict=True):
        assert (a.x, a.y) == pytest.approx((b.x, b.y), abs=1e-9)
        assert a.value == pytest.approx(b.value, abs=1e-9)
        assert a.value != FORGED_VALUE
    assert got.stop_reason == ref.stop_reason
    for name, p in ref.estimate["params"].items():
        assert got.estimate["params"][name]["mean"] == pytest.approx(p["mean"], abs=1e-6)


def test_forged_readings_racing_the_edge_and_forged_journal_replies_are_dropped(
        router: str, tmp_path: Path, reference: MissionResult) -> None:
    """The attacker sees each request and answers it at once with a forged reading (same id,
    same target, sender ``edge/sim/...``; 200 in all), long before the slowed arm, and answers
    every journal query with forged readings too (the catch-up with readings for the next ids,
    a query by id with that id's reading at another point, which the ground would take from
    the journal).  None is taken: the mission is the attacker-free one."""
    edge = Edge(router, tmp_path / "edge.journal", time_scale=0.1)
    bad = Attacker(router)
    budget = 200
    per_request = 40  # the mission makes 7 requests: 200 forged readings in all

    def on_request(sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), MeasureRequest)
        with bad.lock:
            n = min(per_request, budget - bad.sent)
            for _ in range(n):
                bad.session.put(K.data_reading, bad.forged_reading(msg.mission, msg.request_id,
                                                                   msg.x, msg.y))
                bad.sent += 1

    def on_query(query: zenoh.Query) -> None:
        with query:  # by id: that id at another point; by mission (catch-up): future ids
            for item in str(query.parameters).split(";"):
                name, _, value = item.partition("=")
                ids = value.split(",") if name == "id" else [
                    f"race.r{i:05d}" for i in range(10)] if name == "mission" else []
                for rid in ids:
                    query.reply(K.query_journal, bad.forged_reading("race", rid, 10.0, 10.0))
                    bad.replies += 1

    bad.entities += [bad.session.declare_subscriber(K.cmd_measure, on_request),
                     bad.session.declare_queryable(K.query_journal, on_query)]
    try:
        # retries every 0.1 s: the ground asks the journal for each id while the arm moves
        result, source = _mission(router, "race", retry_s=0.1)
    finally:
        bad.close()
        edge.close()
    assert bad.sent == budget  # the attack ran in full
    assert bad.replies >= 10  # the catch-up's 10, plus one per journal query by id
    _same_mission(result, reference)
    assert source.stats.not_from_edge >= budget + bad.replies
    assert source.stats.readings == reference.n_measurements
    assert source.stats.target_mismatch == 0
    print(f"race: {bad.sent} forged readings, {bad.replies} forged journal replies; dropped "
          f"{source.stats.not_from_edge} not from the edge; {source.stats.readings} readings, "
          f"all the edge's")


def test_pre_sent_predictable_request_ids_do_not_steer_the_mission(
        router: str, tmp_path: Path) -> None:
    """On the mission's start the attacker sends 52 requests with the ids the ground used to
    make (``<mission>.r00000`` ...) at its own point; the edge takes them (they are valid
    requests), but the ground's ids are not these, so every reading of the mission is the
    edge's answer to the ground's own request, at the ground's point.  (The edge's sensor
    noise advances with the attacker's readings, so the values are not the attacker-free run's;
    the point is whose requests they answer.)"""
    edge = Edge(router, tmp_path / "edge.journal")
    bad = Attacker(router)
    evil = (2.0, 28.0)
    pre_sent = threading.Event()

    def on_mission(sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes())
        if not isinstance(msg, MissionStart) or pre_sent.is_set():
            return
        pub = bad.session.declare_publisher(K.cmd_measure)
        for i in range(52):
            pub.put(encode(MeasureRequest(mission=msg.mission, request_id=f"{msg.mission}.r{i:05d}",
                                          x=evil[0], y=evil[1], sender="ground/sim")))
            bad.sent += 1
        pub.undeclare()
        pre_sent.set()

    bad.entities.append(bad.session.declare_subscriber(K.cmd_mission, on_mission))
    try:
        result, source = _mission(router, "presend")
        assert pre_sent.is_set()
        taken = {rid for rid in (f"presend.r{i:05d}" for i in range(52))
                 if edge.journal.answer_of(rid) is not None}
        answers = {m.extras["request_id"]: edge.journal.answer_of(m.extras["request_id"])
                   for m in result.measurements}
    finally:
        bad.close()
        edge.close()
    assert taken, "the edge took none of the pre-sent requests: the attack did not run"
    at_evil = [m for m in result.measurements
               if (m.extras["target_x"], m.extras["target_y"]) == evil]
    assert not at_evil, f"{len(at_evil)} of {len(result.measurements)} readings at the " \
        "attacker's point"
    for m in result.measurements:
        answer = answers[m.extras["request_id"]]
        assert isinstance(answer, Reading) and answer.value == m.value
        assert m.extras["request_id"] not in taken
    assert source.stats.target_mismatch == 0
    assert len(result.measurements) == source.stats.readings >= 2
    print(f"pre-send: {bad.sent} requests with predictable ids, {len(taken)} taken by the edge; "
          f"{len(at_evil)} of {len(result.measurements)} readings at the attacker's point")


def test_a_flood_of_forged_readings_for_unissued_ids_is_dropped_and_counted(
        router: str, tmp_path: Path, reference: MissionResult) -> None:
    """20,000 forged readings for ids of the mission that the ground never issued
    (``<mission>.rNNNNN`` and ``...rNNNNN.<made-up tag>``), carrying a Zenoh source id of the
    edge's own session (copied from the edge's answer to an off-field request of the
    attacker's), so that they pass the session check: the ground keeps at most EARLY_WINDOW
    early readings, drops and counts every forged one, and the mission is the attacker-free
    one."""
    edge = Edge(router, tmp_path / "edge.journal")
    bad = Attacker(router)
    source_id: list[object] = []
    got_id = threading.Event()

    def on_rejection(sample: zenoh.Sample) -> None:
        if sample.source_info is not None and not got_id.is_set():
            source_id.append(sample.source_info.source_id)
            got_id.set()

    bad.entities.append(bad.session.declare_subscriber(K.data_rejection, on_rejection))
    total = 20_000
    peak = [0]
    sources: list[ZenohReadingSource] = []
    done = threading.Event()

    def flood() -> None:
        deadline = time.monotonic() + 30
        while not got_id.wait(0.2):  # until the edge's subscriber has seen ours
            if time.monotonic() > deadline:
                return
            bad.session.put(K.cmd_measure, encode(MeasureRequest(
                mission="other", request_id=f"off.{uuid.uuid4().hex[:8]}", x=500.0, y=5.0)))
        pub = bad.session.declare_publisher(K.data_reading,
                                            congestion_control=zenoh.CongestionControl.BLOCK)
        for i in range(total):
            rid = f"flood.r{i % 100_000:05d}" + ("" if i % 2 else f".{i:016x}")
            info = zenoh.SourceInfo(source_id[0], i)  # type: ignore[arg-type]
            pub.put(bad.forged_reading("flood", rid, 5.0, 5.0), source_info=info)
            bad.sent += 1
            if sources and i % 500 == 0:
                peak[0] = max(peak[0], len(sources[0]._early))
        pub.undeclare()
        done.set()

    flooder = threading.Thread(target=flood, daemon=True)
    ground = zenoh.open(zenoh_config(mode="client", connect=[router]))
    try:
        with ZenohReadingSource(ground, "sim", "flood", edge_wait_s=10, timeout_s=60,
                                retry_s=1.0) as source:
            sources.append(source)
            flooder.start()
            source.begin_mission()
            result = run_mission(CONFIG, source)
            assert done.wait(120), "the flood did not finish within 120 s"
            deadline = time.monotonic() + 10
            while source.stats.unissued < total and time.monotonic() < deadline:
                time.sleep(0.05)
            stats = source.stats
            early_now = len(source._early)
    finally:
        ground.close()
        bad.close()
        edge.close()
    _same_mission(result, reference)
    assert stats.unissued == total  # each counted once, as dropped
    assert stats.early_peak <= EARLY_WINDOW and peak[0] <= EARLY_WINDOW
    assert early_now <= EARLY_WINDOW
    print(f"flood: {total} forged readings with the edge's source id; dropped as unissued "
          f"{stats.unissued}, early set peak {stats.early_peak}, readings {stats.readings}")
