"""A full journal filesystem (issue 16 item 3), on a real, small tmpfs mounted by the test.

Each test mounts a 64 KiB tmpfs (root only: marker ``root``), puts the journal on it, fills the
rest with a filler file until ``ENOSPC``, and checks that the failed journal write is answered
with a ``storage_error`` rejection, that the edge reports itself unhealthy, and that once the
filler is removed the request is carried out and answered with exactly one reading under the
same request id, without the ground asking again.

tmpfs hands out space in 4 KiB pages: a record that fits in the journal's last, partly used
page is written even when the filesystem is full, the next one that needs a new page is not.
:func:`position` pads the journal (with real records) so that the write that fails is the one
the test means: the ``accepted``, ``started`` or ``answer`` record of the request.
"""

from __future__ import annotations

import contextlib
import errno
import os
import random
import string
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import pytest
from test_edge_executor import SCENE, Outbox, measure
from test_edge_zenoh import EdgeProcess, edges, ground_factory, router  # noqa: F401 - fixtures

from edge.executor import Executor
from edge.journal import HEADER, Journal, read_records, scan_journal
from edge.sim_driver import SimDriver
from protocol.keys import keys
from protocol.messages import EdgeState, Reading, Reason, Rejection, Status

pytestmark = pytest.mark.root

PAGE = 4096


@pytest.fixture
def small_fs(tmp_path: Path) -> Iterator[Path]:
    """A 64 KiB tmpfs mounted on a fresh directory, unmounted (and removed) afterwards."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k,mode=0700", "tmpfs", str(mnt)],
                   check=True, capture_output=True)
    try:
        yield mnt
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
        with contextlib.suppress(OSError):
            mnt.rmdir()


def fill(directory: Path) -> Path:
    """Fill the filesystem of ``directory`` with whole pages until ENOSPC; returns the file."""
    filler = directory / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        while True:
            try:
                os.write(fd, b"\0" * PAGE)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC
                break
    finally:
        os.close(fd)
    return filler


def frame_sizes(path: Path) -> list[int]:
    data = path.read_bytes()
    sizes, pos = [], 0
    while pos < len(data):
        n = HEADER.size + int.from_bytes(data[pos + 2 : pos + 6], "little")
        sizes.append(n)
        pos += n
    return sizes


def record_sizes(tmp_path: Path, payload: bytes) -> tuple[int, int, int]:
    """Sizes of the accepted, started and answer records the executor writes for ``payload``
    (measured on a scratch journal on an ordinary disk)."""
    scratch = tmp_path / "scratch"
    out = Outbox()
    j = Journal(scratch)
    ex = Executor(SimDriver(SCENE), j, publish=out)
    ex.start()
    ex.handle("measure", payload)
    ex.wait_idle()
    ex.stop()
    j.close()
    header, accepted, started, answer = frame_sizes(scratch)
    return accepted, started, answer


def position(journal: Path, free: int) -> None:
    """Append ``abort`` records (real ones, of distinct made-up missions) to ``journal`` until
    exactly ``free`` bytes are left in its last page."""
    alphabet = string.ascii_letters + string.digits
    rng = random.Random(7)
    by_size: dict[int, int] = {}  # record size -> mission name length
    for n in range(1, 100):
        rec = {"t": "abort", "mission": "p" * n, "time": time.time()}
        by_size.setdefault(HEADER.size + len(msgpack.packb(rec, use_bin_type=True)), n)
    small, big = min(by_size), max(by_size)
    used: set[str] = set()
    with Journal(journal) as j:
        while need := (PAGE - free - journal.stat().st_size) % PAGE:
            if need in by_size:
                n = by_size[need]
            elif small <= need <= big + small:
                n = by_size[small]
            else:
                n = by_size[big]
            name = "".join(rng.choice(alphabet) for _ in range(n))
            if name not in used:
                used.add(name)
                j.set_aborted(name, True)
    assert PAGE - journal.stat().st_size % PAGE == free


def wait_for(pred, timeout: float = 10.0):
    deadline = time.monotonic() + timeout
    while not (v := pred()):
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)
    return v


@pytest.mark.parametrize("failing", ["accepted", "started", "answer"])
def test_a_full_disk_is_answered_storage_error_and_the_request_completes_once_space_returns(
    small_fs: Path, tmp_path: Path, failing: str
) -> None:
    payload = measure("s.r1", 12.0, 17.0, mission="s")
    accepted, started, answer = record_sizes(tmp_path, payload)
    journal = small_fs / "edge.journal"
    free = {"accepted": accepted - 1, "started": accepted + 1,
            "answer": accepted + started + 1}[failing]
    position(journal, free)
    out = Outbox()
    j = Journal(journal)
    drv = SimDriver(SCENE)
    ex = Executor(drv, j, publish=out, storage_retry_s=0.1)
    ex.start()
    filler = fill(small_fs)
    size_full = journal.stat().st_size
    try:
        ex.handle("measure", payload)
        rej = out.wait(lambda: next(iter(out.of(Rejection)), None))
        assert (rej.request_id, rej.reason) == ("s.r1", Reason.STORAGE_ERROR)
        assert "No space left" in rej.message or "ENOSPC" in rej.message
        wait_for(lambda: ex.status().state == EdgeState.UNHEALTHY)
        assert any(s.state == EdgeState.UNHEALTHY for s in out.of(Status))
        time.sleep(0.3)  # several retries fail meanwhile; nothing is answered twice
        ex.handle("measure", payload)  # the ground's retry is not ignored: told why
        out.wait(lambda: len(out.of(Rejection)) >= 2)
        assert all(r.reason == Reason.STORAGE_ERROR for r in out.of(Rejection))
        assert out.of(Reading) == []
        # a failed write leaves no partial record behind: the file is whole records only
        # between writes (the executor's retries go on meanwhile; under the journal's lock
        # none is half done: one run read a retry's 1-byte frame start before its truncation)
        with j._lock:
            data, size = journal.read_bytes(), journal.stat().st_size
        assert scan_journal(data).damage == ()
        written = {"accepted": 0, "started": accepted, "answer": accepted + started}[failing]
        assert size == size_full + written
    finally:
        filler.unlink()
    (reading,) = out.wait(lambda: out.of(Reading), timeout=10)  # no new request needed
    ex.wait_idle()
    time.sleep(0.3)
    assert [r.request_id for r in out.of(Reading)] == ["s.r1"] and not reading.replay
    assert drv.reads == 1 and j.executions("s.r1") == 1
    wait_for(lambda: ex.status().state == EdgeState.IDLE)
    ex.stop()
    j.close()
    with Journal(journal) as again:  # intact, no torn or partial record
        assert again.torn_bytes == 0 and again.executions("s.r1") == 1
    assert [r["rid"] for r in read_records(journal) if r["t"] == "answer"] == ["s.r1"]


def test_a_full_journal_disk_over_zenoh_answers_storage_error_then_one_reading(
    small_fs: Path, router, edges, ground_factory, tmp_path  # noqa: F811
) -> None:
    """A real edge process with its journal on a full 64 KiB tmpfs, asked over real Zenoh: the
    ``started`` record cannot be written; the ground hears ``storage_error`` and an unhealthy
    status; once space is freed the edge retries by itself and the reading arrives, once."""
    from protocol.messages import MeasureRequest, encode

    k = keys("zt-full")
    req = MeasureRequest(mission="full", request_id="full.r1", x=12.0, y=17.0)
    accepted, started, answer = record_sizes(tmp_path, encode(req))
    journal = small_fs / "edge.journal"
    position(journal, accepted + 1)  # the accepted record fits, the started one does not
    g = ground_factory(k)
    edge = EdgeProcess(router, k.instrument, journal, "--log", str(tmp_path / "edge.mcap"))
    edges.append(edge)
    g.wait(lambda: g.edge_alive())
    g.wait(lambda: g.statuses)
    filler = fill(small_fs)
    try:
        deadline = time.monotonic() + 15
        while not g.rejections:  # a put may race the edge's subscription: resend until heard
            assert time.monotonic() < deadline, edge.log.read_text()
            g.send("measure", encode(req))
            time.sleep(0.5)
        rej = g.rejections[0]
        assert (rej.request_id, rej.reason) == ("full.r1", Reason.STORAGE_ERROR), rej
        g.wait(lambda: g.statuses[-1].state == EdgeState.UNHEALTHY)
        assert g.readings == []
    finally:
        filler.unlink()
    (reading,) = g.reading("full.r1", timeout=15)
    time.sleep(0.5)
    assert [m.request_id for m in g.readings] == ["full.r1"] and not reading.replay
    g.wait(lambda: g.statuses[-1].state == EdgeState.IDLE)
    assert edge.stop() == 0
    assert [r["rid"] for r in read_records(journal) if r["t"] == "answer"] == ["full.r1"]
    with Journal(journal) as j:
        assert j.torn_bytes == 0 and j.executions("full.r1") == 1
