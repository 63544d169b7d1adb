"""The ground prints the edge's reason when the edge cannot take a reading for now (issue 16, 3).

An edge whose journal's disk is full answers a request with the rejection ``storage_error``
(its message names the journal and the error) and takes it once space is back.  The ground
must say so on stderr, in one line naming the request and the edge's message, keep asking with
the same id, and take the reading when it comes; before issue 16 the refusal was final after
three attempts (or, without the reason in the protocol, the ground waited silently until its
timeout).

The edge here is a scripted protocol peer in this process (real Zenoh session, real advanced
publishers, liveliness token and journal queryable, readings from the simulated sensor): it
refuses the first request ``REFUSALS`` times with ``storage_error``, then answers every
request.  The ground is a real ``ii ground`` process through a real router process.
"""

from __future__ import annotations

import threading
import time

import zenoh
import zenoh.ext as zext
from runtimeutil import SCENE, Proc, free_endpoint, ground_argv, processes, router_argv

from protocol.keys import keys
from protocol.messages import MeasureRequest, Reading, Reason, Rejection, decode, encode
from protocol.session import zenoh_config

K = keys("sim")
REFUSALS = 3
DISK_FULL = "journal /var/lib/intelligent-instrument/edge.journal: [Errno 28] No space left " \
            "on device"


class RefusingEdge:
    """Refuses the first request REFUSALS times with storage_error, then answers readings."""

    def __init__(self, endpoint: str) -> None:
        from sim.scene import Scene, Sensor, parse_shape

        self.sensor = Sensor(Scene(parse_shape(SCENE)), seed=1)
        self.session = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
        self.lock = threading.Lock()
        self.first: str | None = None
        self.refused = 0
        self.answers: dict[str, bytes] = {}
        self.seq = 0
        s = self.session
        adv = {"cache": zext.CacheConfig(max_samples=100), "publisher_detection": True,
               "sample_miss_detection": zext.MissDetectionConfig(heartbeat=0.5)}
        self.readings = zext.declare_advanced_publisher(s, K.data_reading, **adv)
        self.rejections = zext.declare_advanced_publisher(s, K.data_rejection, **adv)
        self.entities = [
            self.readings, self.rejections,
            s.liveliness().declare_token(K.alive_edge),
            s.declare_queryable(K.query_journal, lambda q: q.drop()),
            s.declare_subscriber(K.cmd_measure, self._on_request),
        ]

    def _stamp(self) -> dict:
        self.seq += 1
        return {"sender": "edge/sim/scripted", "seq": self.seq, "time": time.time()}

    def _on_request(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), MeasureRequest)
        with self.lock:
            self.first = self.first or msg.request_id
            if msg.request_id == self.first and self.refused < REFUSALS:
                self.refused += 1
                self.rejections.put(encode(Rejection(
                    mission=msg.mission, request_id=msg.request_id,
                    reason=Reason.STORAGE_ERROR, message=DISK_FULL, **self._stamp())))
                return
            if msg.request_id not in self.answers:
                now = time.time()
                self.answers[msg.request_id] = encode(Reading(
                    mission=msg.mission, request_id=msg.request_id, target_x=msg.x,
                    target_y=msg.y, x=msg.x, y=msg.y, value=self.sensor.read(msg.x, msg.y),
                    joints=(0.0, 0.0, 0.0), motors=(0.0, 0.0, 0.0), move_time=0.0,
                    t_received=now, t_read=now, **self._stamp()))
            self.readings.put(self.answers[msg.request_id])

    def close(self) -> None:
        for e in reversed(self.entities):
            e.undeclare()
        self.session.close()


def test_ground_prints_the_edges_storage_error_and_takes_the_reading_once_it_comes(
        tmp_path) -> None:
    endpoint = free_endpoint()
    with processes() as procs:
        r = Proc("router", router_argv(endpoint))
        procs.append(r)
        r.wait_for("router ready")
        edge = RefusingEdge(endpoint)
        try:
            g = Proc("ground", ground_argv(endpoint, extra=[
                "--max-measurements", "3", "--retry", "0.3", "--reading-timeout", "60",
                "--no-log", "--mission-id", "full"]), cwd=tmp_path)
            procs.append(g)
            assert g.wait(120) == 0, g.tail()
        finally:
            edge.close()
    assert edge.refused == REFUSALS and edge.first is not None
    said = [ln for ln in g.err if "refused" in ln]
    # once per request and reason, though the edge said it three times
    assert said == [f"ii ground: sim: edge refused {edge.first} for now: storage_error: "
                    f"{DISK_FULL}; retrying"], g.tail(40)
    assert f"ii ground: sim: edge answered {edge.first} after {REFUSALS} refusal(s) " \
           "(last: storage_error)" in g.err
    assert sum("readings]" in ln for ln in g.err) >= 3  # the mission went on to its end
