"""The edge journal: durability across reopen, torn last records, corruption, exactly-once books.

The SIGKILL-between-accept-and-answer test with a real edge process is in test_edge_zenoh.py.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from edge.journal import (
    HEADER,
    Accepted,
    Journal,
    JournalCorruptError,
    JournalError,
    read_records,
)
from protocol.messages import Reading, Reason, Rejection

REPO = Path(__file__).resolve().parents[1]


def reading(rid: str, value: float = 0.5, mission: str = "m") -> Reading:
    return Reading(
        mission=mission,
        request_id=rid,
        target_x=1,
        target_y=2,
        x=1,
        y=2,
        value=value,
        joints=(1, 2, 3),
        motors=(4, 5, 6),
        move_time=1.0,
        t_received=10.0,
        t_read=11.0,
    )


def acc(rid: str, mission: str = "m") -> Accepted:
    return Accepted(rid, mission, 1.0, 2.0, "home", 10.0)


def test_accept_start_answer_survive_reopen(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "j"
    with Journal(path) as j:
        j.accept(acc("a"))
        j.accept(acc("b"))
        j.accept(acc("c", mission="other"))
        assert j.start("a") == 1
        j.answer(reading("a", 0.25))
        j.start("b")
        j.answer(Rejection(mission="m", request_id="z", reason=Reason.OFF_FIELD), target=(30, 1))
        j.set_estop(True)
        j.set_aborted("m", True)
    with Journal(path) as j:
        assert [p.request_id for p in j.pending()] == ["b", "c"]
        assert j.executions("a") == 1 and j.attempts("b") == 1 and j.executions("b") == 0
        assert j.answer_of("a") == reading("a", 0.25)
        assert j.answer_of("z").reason == Reason.OFF_FIELD
        assert j.target_of("z") == (30.0, 1.0) and j.target_of("a") == (1.0, 2.0)
        assert j.n_readings == 1 and j.estop and j.aborted_missions == {"m"}
        assert [m.request_id for m in j.answers()] == ["a", "z"]
        assert [m.request_id for m in j.answers(mission="m", ids=["a"])] == ["a"]
        assert j.torn_bytes == 0
        j.set_estop(False)
        j.set_aborted("m", False)
    with Journal(path) as j:
        assert not j.estop and not j.aborted_missions


def test_exactly_once_guards(tmp_path: Path) -> None:
    with Journal(tmp_path / "j") as j:
        j.accept(acc("a"))
        with pytest.raises(JournalError, match="already in the journal"):
            j.accept(acc("a"))
        with pytest.raises(JournalError, match="never accepted"):
            j.start("nope")
        j.start("a")
        j.answer(reading("a"))
        with pytest.raises(JournalError, match="already answered"):
            j.answer(reading("a"))
        with pytest.raises(JournalError, match="already answered"):
            j.start("a")
        assert j.executions("a") == 1


@pytest.mark.parametrize("cut", [1, 5, HEADER.size, HEADER.size + 3, -1])
def test_torn_last_record_ignored_and_truncated(tmp_path: Path, cut: int) -> None:
    path = tmp_path / "j"
    with Journal(path) as j:
        j.accept(acc("a"))
        j.start("a")
    good_size = path.stat().st_size
    with Journal(path) as j:
        j.answer(reading("a"))
    data = path.read_bytes()
    last = len(data) - good_size
    keep = cut if cut > 0 else last - 1  # -1: all but the final byte
    path.write_bytes(data[: good_size + keep])
    with Journal(path) as j:
        assert j.torn_bytes == keep
        assert j.executions("a") == 0 and [p.request_id for p in j.pending()] == ["a"]
        j.answer(reading("a", 0.75))  # appends cleanly after the truncation
    with Journal(path) as j:
        assert j.torn_bytes == 0 and j.answer_of("a").value == 0.75


def test_bad_crc_at_the_end_is_torn_in_the_middle_is_corruption(tmp_path: Path) -> None:
    path = tmp_path / "j"
    with Journal(path) as j:
        j.accept(acc("a"))
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF  # last record's payload damaged: torn
    path.write_bytes(bytes(data))
    with Journal(path) as j:
        assert j.torn_bytes > 0 and not j.known("a")
        j.accept(acc("a"))
        j.accept(acc("b"))
    data = bytearray(path.read_bytes())
    records = read_records(path)
    assert [r["t"] for r in records] == ["header", "accepted", "accepted"]
    # damage the first 'accepted' record, with a valid one after it
    (length,) = struct.unpack_from("<I", data, 2)
    first = HEADER.size + length
    data[first + HEADER.size + 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(JournalCorruptError, match="not a torn last record"):
        Journal(path)


def test_fsync_on_every_record(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append(fd), real(fd))[1])
    with Journal(tmp_path / "j") as j:
        n0 = len(calls)
        j.accept(acc("a"))
        j.start("a")
        j.answer(reading("a"))
        assert len(calls) - n0 == 3


def test_sigkill_of_a_writer_leaves_a_readable_journal(tmp_path: Path) -> None:
    """A process appending records killed with SIGKILL: every complete record survives."""
    path = tmp_path / "j"
    script = (
        "import sys, time\n"
        "from edge.journal import Journal, Accepted\n"
        "j = Journal(sys.argv[1])\n"
        "i = 0\n"
        "while True:\n"
        "    j.accept(Accepted(f'r{i}', 'm', 1.0, 2.0, 'home', time.time()))\n"
        "    print(i, flush=True)\n"
        "    i += 1\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, str(path)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    try:
        acknowledged = -1
        for _ in range(50):
            acknowledged = int(proc.stdout.readline())
    finally:
        proc.kill()
        proc.wait(10)
    with Journal(path) as j:
        n = len(j.pending())
        # every record acknowledged (fsync'd before the print) is there, in order
        assert n >= acknowledged + 1
        assert [p.request_id for p in j.pending()] == [f"r{i}" for i in range(n)]
