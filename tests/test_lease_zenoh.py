"""The lease queryable of a real edge server over a real Zenoh router: grants, refusals naming
the holder, release, and a malformed lease request refused with one error reply."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from runtimeutil import SCENE, free_endpoint

from ground.remote.pool import request_lease
from protocol.keys import keys
from protocol.session import zenoh_config


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = free_endpoint()
    session = zenoh.open(zenoh_config(mode="router", listen=[endpoint]))
    try:
        yield endpoint
    finally:
        session.close()


def test_the_edges_lease_query_grants_one_ground_names_it_to_others_and_refuses_garbage(
        router: str, tmp_path: Path) -> None:
    from edge.journal import Journal, read_records
    from edge.server import EdgeServer
    from edge.sim_driver import SimDriver
    from sim.scene import Scene, parse_shape

    edge_session = zenoh.open(zenoh_config(mode="client", connect=[router]))
    journal = Journal(tmp_path / "edge.journal", fsync=False)
    driver = SimDriver(Scene(parse_shape(SCENE)), seed=1)
    server = EdgeServer(edge_session, keys("sim"), driver, journal, lease_s=2.0,
                        sender=f"edge/sim/{uuid.uuid4().hex[:6]}")
    server.start()
    ground = zenoh.open(zenoh_config(mode="client", connect=[router]))
    try:
        deadline = time.monotonic() + 20
        while (a := request_lease(ground, "sim", "m1", "ground/pool/a")) is None:
            assert time.monotonic() < deadline, "the edge's lease queryable never answered"
        assert a.granted and a.holder == "ground/pool/a" and a.lease_s == 2.0 and a.epoch == 1
        b = request_lease(ground, "sim", "m2", "ground/pool/b")
        assert b is not None and not b.granted and b.holder == "ground/pool/a"
        assert "ground/pool/a" in b.message and b.ttl_s > 1.0
        gone = request_lease(ground, "sim", "m1", "ground/pool/a", release=True)
        assert gone is not None and not gone.granted and gone.holder == ""
        b = request_lease(ground, "sim", "m2", "ground/pool/b")
        assert b is not None and b.granted and b.epoch == 2
        errors = [r.err.payload.to_bytes() for r in ground.get(
            keys("sim").query_lease, payload=b"\xc1garbage", timeout=5.0) if r.err is not None]
        assert len(errors) == 1 and errors[0].startswith(b"lease request: ")
        types = [r["t"] for r in read_records(tmp_path / "edge.journal")]
        assert types.count("lease") == 2 and types.count("lease_end") == 1
    finally:
        ground.close()
        server.close()
        driver.close()
        journal.close()
