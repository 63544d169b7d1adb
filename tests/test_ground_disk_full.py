"""The ground's own log disk fills up mid-mission (issue 16, 3; root: it mounts a small tmpfs).

A real router, edge and ``ii ground`` (processes) run a mission whose MCAP log lives on a
tmpfs of 320 KiB, too small for the whole log (about 55 KiB per reading).  When a write fails
with ENOSPC the ground must end with one line on stderr naming the file and the problem -- no
traceback -- and leave a log that holds every reading it synced.  Once there is space (the
tmpfs is remounted larger), ``ii ground --resume --log`` the same file finishes the mission
with every reading taken once by the edge and logged once by the ground.  The test mounts the
tmpfs and unmounts it, also when it fails.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
from runtimeutil import (
    Proc,
    edge_argv,
    exactly_once,
    free_endpoint,
    ground_argv,
    processes,
    router_argv,
)

pytestmark = [pytest.mark.root, pytest.mark.slow]

MISSION = ["--tolerance", "0.5", "--mission-id", "diskfull"]


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 320 KiB tmpfs mounted on a fresh directory (unmounted at the end)."""
    if shutil.which("mount") is None:
        pytest.skip("needs mount(8)")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=320k,mode=0755", "ii-test-disk",
                    str(mnt)], check=True, capture_output=True, timeout=30)
    try:
        yield mnt
    finally:
        done = subprocess.run(["umount", str(mnt)], capture_output=True, timeout=30)
        if done.returncode != 0:  # a process of a failed test may still hold it
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=30)


def test_a_full_log_disk_ends_the_ground_with_one_line_and_resume_finishes_it(
        tmp_path: Path, small_disk: Path) -> None:
    from ground.logs.reader import load_mission

    log = small_disk / "m.mcap"
    journal = tmp_path / "edge.journal"
    endpoint = free_endpoint()
    with processes() as procs:
        r = Proc("router", router_argv(endpoint))
        procs.append(r)
        r.wait_for("router ready")
        e = Proc("edge", edge_argv(endpoint, journal))
        procs.append(e)
        e.wait_for("edge ready")
        g = Proc("ground", ground_argv(endpoint, extra=[*MISSION, "--log", str(log)]),
                 cwd=tmp_path)
        procs.append(g)
        assert g.wait(300) == 1, g.tail()
        err = [ln for ln in g.err if not ln.startswith(("[", "scene:"))]  # progress lines
        assert "Traceback" not in "\n".join(g.err), g.tail(60)
        assert len(err) == 1, g.tail()
        line = err[0]
        print(line)
        assert re.fullmatch(
            rf"ii ground: sim: mission log {re.escape(str(log))}: cannot write: No space left "
            rf"on device \(ENOSPC\); (\d+) reading\(s\) kept: free space, then go on with "
            rf"--resume --log {re.escape(str(log))}", line), line
        kept = int(re.search(r"; (\d+) reading", line).group(1))  # type: ignore[union-attr]
        before = load_mission(log)
        assert len(before.readings) == kept >= 1
        assert not before.complete  # no footer: the writer stopped at the failed write

        # space is back: the same command with --resume finishes the mission
        subprocess.run(["mount", "-o", "remount,size=16m", str(small_disk)], check=True,
                       capture_output=True, timeout=30)
        g2 = Proc("ground2", ground_argv(endpoint, extra=[*MISSION, "--log", str(log),
                                                          "--resume"]), cwd=tmp_path)
        procs.append(g2)
        assert g2.wait(300) == 0, g2.tail()
        assert any(f"resuming mission diskfull from {log} ({kept} readings)" in ln
                   for ln in g2.err), g2.tail()
    after = load_mission(log)
    assert after.complete and len(after.readings) > kept
    assert after.context["request_nonce"] == before.context["request_nonce"]
    exactly_once(journal, log, "diskfull", expected=len(after.readings))
    assert os.path.getsize(log) > 320 * 1024  # it did not fit on the small disk
