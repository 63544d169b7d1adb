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

Adversarial figures (attempts per run of this module; "held": the mission's readings, values
and result equal the attacker-free run and every forged message was counted as dropped):

======================================================================  ========  ==========
case                                                                    attempts  held
======================================================================  ========  ==========
forged readings racing the edge (sniffed id and target, plain put)          200    yes
forged journal replies from a second queryable                         (each q.)  yes
pre-sent predictable ids ``<mission>.rNNNNN`` at the attacker's point        52    yes
forged readings for ids never issued, with the edge's own source id      20,000    yes, early
                                                                                   set <= 8
same, today's code (before issue 16): early set grew to                  20,000    no: 20,000
======================================================================  ========  ==========

Not held on the loopback default, by design (README: it trusts every local process): a local
process that copies the edge's Zenoh source id into its own samples *and* answers the pending
id before the edge does; or one that declares a second edge publisher (then the ground takes
nothing: a denial of service).  Both are refused by the router's access control under
``deploy/`` (only instrument A's edge may put on ``ii/A/data/**``; tests/test_security.py).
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


def _mission(endpoint: str, mission_id: str, **kw: object) -> tuple[MissionResult,
                                                                     ZenohReadingSource]:
    ground = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
    try:
        with ZenohReadingSource(ground, "sim", mission_id, edge_wait_s=10, timeout_s=60,
                                retry_s=1.0, **kw) as source:  # type: ignore[arg-type]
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
    every journal query with forged readings too.  None is taken: the mission is the
    attacker-free one."""
    edge = Edge(router, tmp_path / "edge.journal", time_scale=0.05)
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
        with query:
            for item in str(query.parameters).split(";"):
                name, _, value = item.partition("=")
                for rid in value.split(",") if name == "id" else ():
                    query.reply(K.query_journal, bad.forged_reading("race", rid, 10.0, 10.0))

    bad.entities += [bad.session.declare_subscriber(K.cmd_measure, on_request),
                     bad.session.declare_queryable(K.query_journal, on_query)]
    try:
        result, source = _mission(router, "race")
    finally:
        bad.close()
        edge.close()
    assert bad.sent == budget  # the attack ran in full
    _same_mission(result, reference)
    assert source.stats.not_from_edge >= budget
    assert source.stats.readings == reference.n_measurements
    assert source.stats.target_mismatch == 0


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
