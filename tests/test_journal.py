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


# --------------------------------------------------------------------------- damage (issue 16)


def thirteen_readings(path: Path) -> list[int]:
    """A journal of 13 answered requests; returns the byte offset of every frame."""
    with Journal(path) as j:
        for i in range(13):
            j.accept(acc(f"r{i}"))
            j.start(f"r{i}")
            j.answer(reading(f"r{i}", 0.01 * i))
    data = path.read_bytes()
    offsets, pos = [], 0
    while pos < len(data):
        offsets.append(pos)
        (length,) = struct.unpack_from("<I", data, pos + 2)
        pos += HEADER.size + length
    assert pos == len(data) and len(offsets) == 1 + 3 * 13
    return offsets


@pytest.mark.parametrize("bit", range(32))
def test_a_flipped_length_bit_in_a_middle_record_stops_the_edge_naming_the_offset(
    tmp_path: Path, bit: int
) -> None:
    """Issue 16 case: one flipped bit in the length of frame 1 of a 13-reading journal must not
    turn it into its bare header; it stops the edge with an error naming frame 1's offset."""
    path = tmp_path / "j"
    offsets = thirteen_readings(path)
    data = bytearray(path.read_bytes())
    struct.pack_into("<I", data, offsets[1] + 2, struct.unpack_from("<I", data, offsets[1] + 2)[0]
                     ^ (1 << bit))
    path.write_bytes(bytes(data))
    with pytest.raises(JournalCorruptError, match=f"byte {offsets[1]}\\b") as err:
        Journal(path)
    assert err.value.offset == offsets[1]
    assert path.read_bytes() == bytes(data)  # nothing truncated


@pytest.mark.parametrize("frame", [0, 1, 7, 20, 38])
@pytest.mark.parametrize("where", ["magic", "length", "crc", "payload"])
def test_damage_anywhere_but_the_last_record_stops_the_edge(
    tmp_path: Path, frame: int, where: str
) -> None:
    path = tmp_path / "j"
    offsets = thirteen_readings(path)
    data = bytearray(path.read_bytes())
    at = offsets[frame] + {"magic": 0, "length": 5, "crc": 7, "payload": HEADER.size + 3}[where]
    data[at] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(JournalCorruptError) as err:
        Journal(path)
    assert err.value.offset == offsets[frame] and str(offsets[frame]) in str(err.value)
    assert path.read_bytes() == bytes(data)


def test_a_length_past_the_end_with_a_valid_frame_after_it_is_corruption(tmp_path: Path) -> None:
    """Frames after a record whose length points past EOF (e.g. the file was spliced): not torn."""
    path = tmp_path / "j"
    offsets = thirteen_readings(path)
    data = bytearray(path.read_bytes())
    struct.pack_into("<I", data, offsets[30] + 2, len(data))  # points past the end
    path.write_bytes(bytes(data))
    with pytest.raises(JournalCorruptError, match="valid record"):
        Journal(path)


def test_a_torn_last_record_whose_length_points_past_the_end_is_truncated(tmp_path: Path) -> None:
    path = tmp_path / "j"
    offsets = thirteen_readings(path)
    data = bytearray(path.read_bytes())
    struct.pack_into("<I", data, offsets[-1] + 2, 1 << 30)  # the last length, garbled
    path.write_bytes(bytes(data))
    with Journal(path) as j:
        assert j.torn_bytes == len(data) - offsets[-1]
        assert j.executions("r12") == 0 and j.executions("r11") == 1
    assert path.stat().st_size == offsets[-1]


def test_garbage_in_place_of_a_journal_is_refused_at_byte_zero(tmp_path: Path) -> None:
    path = tmp_path / "j"
    path.write_bytes(os.urandom(3000))
    with pytest.raises(JournalCorruptError) as err:
        Journal(path)
    assert err.value.offset == 0


def ii(*args: str) -> subprocess.CompletedProcess:
    """``ii ARGS`` as its own process (``ii journal`` execs ``python -m edge journal``)."""
    return subprocess.run(
        [sys.executable, "-m", "ground", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        timeout=60,
    )


def journal_cli(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str, str]:
    """``ii journal ARGS`` in this process: (exit code, stdout, stderr)."""
    from edge.__main__ import main

    code = main(["journal", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_ii_journal_check_dump_and_salvage(tmp_path: Path, capsys) -> None:
    import json

    path = tmp_path / "j"
    offsets = thirteen_readings(path)
    intact = ii("journal", "check", str(path))  # through `ii`, which execs the edge's CLI
    assert intact.returncode == 0, intact.stderr
    assert "intact" in intact.stdout and "40 records" in intact.stdout
    assert "13 readings" in intact.stdout

    code, out, _ = journal_cli(capsys, "dump", str(path))
    dumped = [json.loads(line) for line in out.splitlines()]
    assert code == 0 and [d["offset"] for d in dumped] == offsets
    assert dumped[3]["record"]["t"] == "answer" and dumped[3]["record"]["msg"]["kind"] == "reading"
    assert dumped[3]["record"]["msg"]["request_id"] == "r0"

    data = bytearray(path.read_bytes())
    data[offsets[6] + HEADER.size + 4] ^= 0x01  # the answer of r1: a CRC mismatch mid-file
    path.write_bytes(bytes(data))
    code, out, err = journal_cli(capsys, "check", str(path))
    assert code == 1 and f"byte {offsets[6]}" in out and "DAMAGED" in out
    code, out, err = journal_cli(capsys, "dump", str(path))
    assert code == 1 and f"byte {offsets[6]}" in err
    assert [json.loads(x)["offset"] for x in out.splitlines()] == offsets[:6] + offsets[7:]

    out_path = tmp_path / "salvaged"
    code, out, err = journal_cli(capsys, "salvage", str(path), "--output", str(out_path))
    assert code == 0, err
    assert "39 records" in out and str(offsets[6]) in out
    assert path.read_bytes() == bytes(data)  # never in place
    with Journal(out_path) as j:
        assert j.executions("r0") == 1 and j.executions("r1") == 0 and j.n_readings == 12
        assert [p.request_id for p in j.pending()] == ["r1"]
    code, _, err = journal_cli(capsys, "salvage", str(path), "--output", str(out_path))
    assert code == 2 and "exists" in err  # a new file, never over an existing one
    code, _, err = journal_cli(capsys, "salvage", str(path), "--output", str(path))
    assert code == 2 and path.read_bytes() == bytes(data)  # never in place
    assert journal_cli(capsys, "check", str(out_path))[0] == 0
    # a torn last record only: the edge opens it (after truncating), so check says 0
    torn = tmp_path / "torn"
    torn.write_bytes(bytes(data[: offsets[6]]) + bytes(data[offsets[7] :])[:-3])
    code, out, _ = journal_cli(capsys, "check", str(torn))
    assert code == 0 and "torn last record" in out
    assert journal_cli(capsys, "check", str(tmp_path / "missing"))[0] == 2
