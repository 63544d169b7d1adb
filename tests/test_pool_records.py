"""The fleet's records (ground/remote/pool.py) without Zenoh: strict decoding, which state wins,
the queue's order, and a worker's replica reloaded from its state directory."""

from __future__ import annotations

from pathlib import Path

import pytest

from ground.mission.config import MissionConfig
from ground.remote.pool import FleetBook, MissionState, Submission, mission_rows
from protocol.keys import keys


def sub(mid: str, instrument: str = "a", t: float = 100.0) -> Submission:
    cfg = MissionConfig(seed=3, n_live=120).to_dict()
    return Submission(mission_id=mid, instrument=instrument, config=cfg, nonce="ab" * 16,
                      submitted=t)


def state(mid: str, what: str, n: int, t: float, instrument: str = "a") -> MissionState:
    return MissionState(mission_id=mid, instrument=instrument, state=what, worker="w1",
                        readings=n, updated=t)


def test_a_submission_round_trips_and_rebuilds_its_mission_config() -> None:
    s = sub("m1")
    again = Submission.from_bytes(s.to_bytes())
    assert again == s
    assert again.mission_config().seed == 3 and again.mission_config().mission_id == "m1"


@pytest.mark.parametrize(("payload", "what"), [
    (b"not json", "not JSON"),
    (b'{"v": 2, "kind": "submission"}', "unknown version"),
    (b'{"v": 1, "kind": "state"}', "not a submission"),
    (b'{"v": 1, "kind": "submission", "mission_id": "m"}', "fields"),
])
def test_a_bad_submission_record_is_refused_naming_the_problem(payload: bytes,
                                                               what: str) -> None:
    with pytest.raises(ValueError, match=what):
        Submission.from_bytes(payload)


def test_a_record_on_another_key_than_its_own_is_refused() -> None:
    book = FleetBook()
    with pytest.raises(ValueError, match="disagree"):
        book.add(keys("b").fleet_mission("m1"), sub("m1", "a").to_bytes())
    assert not book.missions


def test_a_terminal_state_is_never_replaced_by_a_later_running_one() -> None:
    book = FleetBook()
    key = keys("a").fleet_state("m1")
    assert book.add(key, state("m1", "running", 3, 10.0).to_bytes())
    assert book.add(key, state("m1", "done", 12, 20.0).to_bytes())
    assert not book.add(key, state("m1", "running", 5, 30.0).to_bytes())  # a late copy
    assert book.state_of("m1") == "done"


def test_the_queue_offers_the_oldest_unfinished_mission_of_each_instrument(tmp_path: Path) -> None:
    book = FleetBook(tmp_path / "replica")
    for mid, inst, t in (("m1", "a", 1.0), ("m2", "a", 2.0), ("m3", "b", 3.0)):
        book.add(keys(inst).fleet_mission(mid), sub(mid, inst, t).to_bytes())
    assert [s.mission_id for s in book.waiting()] == ["m1", "m3"]
    book.add(keys("a").fleet_state("m1"), state("m1", "done", 9, 5.0).to_bytes())
    assert [s.mission_id for s in book.waiting()] == ["m2", "m3"]
    again = FleetBook(tmp_path / "replica")  # a restarted worker reloads its replica
    assert set(again.missions) == {"m1", "m2", "m3"} and again.state_of("m1") == "done"
    rows = {r["mission_id"]: r for r in mission_rows(again)}
    assert rows["m2"]["state"] == "queued" and rows["m1"]["readings"] == 9


def test_a_standby_asks_for_a_held_lease_only_once_its_holder_has_gone_quiet(
        tmp_path: Path) -> None:
    """A worker that learned the edge's lease time (from a refusal) does not ask for the lease
    of a mission whose holder put a new ``running`` state less than 2/3 of it ago; its own
    states, terminal ones and those reloaded from disk are no sign of a live holder."""
    import time

    from ground.remote.pool import HEARD_FRACTION, PoolConfig, PoolWorker

    w = PoolWorker(None, PoolConfig(worker="w2", state_dir=tmp_path))  # type: ignore[arg-type]
    k = keys("a").fleet_state("m1")
    w.book.add(keys("a").fleet_mission("m1"), sub("m1").to_bytes())
    w.book.add(k, state("m1", "running", 3, 101.0).to_bytes())
    assert not w.holder_heard("m1", time.monotonic())  # the lease time is not known yet
    lease_s = 0.3
    w._lease_s["m1"] = lease_s
    assert w.holder_heard("m1", time.monotonic())
    assert not w.holder_heard("m1", time.monotonic() + HEARD_FRACTION * lease_s + 0.01)
    time.sleep(HEARD_FRACTION * lease_s + 0.05)
    assert not w.holder_heard("m1", time.monotonic())
    w.book.add(k, state("m1", "running", 3, 101.0).to_bytes())  # the same record: no news
    assert not w.holder_heard("m1", time.monotonic())
    w.book.add(k, state("m1", "running", 4, 102.0).to_bytes())
    assert w.holder_heard("m1", time.monotonic())
    # reloaded from the state directory: old news
    again = PoolWorker(None, PoolConfig(worker="w3", state_dir=tmp_path))  # type: ignore[arg-type]
    again._lease_s["m1"] = lease_s
    assert again.book.state_of("m1") == "running" and not again.holder_heard("m1", time.monotonic())
    own = MissionState(mission_id="m1", instrument="a", state="running", worker="w2",
                       readings=5, updated=103.0)
    w.book.add(k, own.to_bytes())
    assert not w.holder_heard("m1", time.monotonic())
    w.book.add(k, state("m1", "done", 9, 104.0).to_bytes())
    assert not w.holder_heard("m1", time.monotonic())
