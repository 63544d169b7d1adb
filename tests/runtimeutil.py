"""Helpers for tests of the Zenoh runtime: real router / edge / ground processes on loopback.

Import from a test module (pytest puts ``tests/`` on ``sys.path``)::

    from runtimeutil import Proc, edge_argv, ground_argv, router_argv, free_endpoint

Every :class:`Proc` collects its stdout and stderr lines in background threads; use
:func:`processes` (a context manager) so that every process started in a test is stopped and
waited for, also when the test fails.  :func:`exactly_once` checks a mission's readings against
the edge journal and the mission log.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable

FAST = ["--n-live", "120"]
"""Mission options that keep test missions quick (fewer live points)."""
SCENE = "circle:11,16,4.5"
"""An easy fixed scene (cm) used by the runtime tests."""


def env(**extra: str) -> dict[str, str]:
    """Environment of child processes: repository importable, unbuffered, plus ``extra``."""
    e = dict(os.environ)
    old = e.get("PYTHONPATH")
    e["PYTHONPATH"] = str(REPO) + (os.pathsep + old if old else "")
    e["PYTHONUNBUFFERED"] = "1"
    e.update(extra)
    return e


def free_endpoint(host: str = "127.0.0.1") -> str:
    """``tcp/HOST:PORT`` with a port that was free a moment ago."""
    from protocol.session import free_port

    return f"tcp/{host}:{free_port(host)}"


def router_argv(listen: str, *extra: str) -> list[str]:
    return [PYTHON, "-m", "ground.cli.router", "--listen", listen, *extra]


def edge_argv(connect: str, journal: Path | str, *, instrument: str = "sim",
              scene: str = SCENE, seed: int = 1, extra: Sequence[str] = ()) -> list[str]:
    return [PYTHON, "-m", "edge", "--mode", "client", "--connect", connect,
            "--connect-timeout", "-1", "--instrument", instrument, "--journal", str(journal),
            "--scene", scene, "--seed", str(seed), "--log-level", "INFO", *extra]


def ground_argv(connect: str, *, instrument: str | Sequence[str] = "sim", scene: str | None = SCENE,
                seed: int = 1, extra: Sequence[str] = ()) -> list[str]:
    names = [instrument] if isinstance(instrument, str) else list(instrument)
    argv = [PYTHON, "-m", "ground", "ground", "--mode", "client", "--connect", connect,
            "--seed", str(seed), *FAST]
    for n in names:
        argv += ["--instrument", n]
    if scene:
        argv += ["--scene", scene]
    return argv + list(extra)


class Proc:
    """A child process whose stdout and stderr lines are collected as they arrive."""

    def __init__(self, name: str, argv: Sequence[str], *, cwd: Path | None = None,
                 popen: Callable[..., subprocess.Popen] | None = None,
                 environ: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = [str(a) for a in argv]
        self.out: list[str] = []
        self.err: list[str] = []
        self._cond = threading.Condition()
        opener = popen or subprocess.Popen
        self.proc = opener(self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, bufsize=1, cwd=cwd,
                           env=environ if environ is not None else env())
        self._threads = [threading.Thread(target=self._pump, args=(s, into), daemon=True)
                         for s, into in ((self.proc.stdout, self.out),
                                         (self.proc.stderr, self.err))]
        for t in self._threads:
            t.start()

    def _pump(self, stream: Any, into: list[str]) -> None:
        for line in stream:
            with self._cond:
                into.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_for(self, pattern: str, timeout_s: float = 60.0, *, stream: str = "out") -> str:
        """Wait for a line matching regex ``pattern`` on ``stream`` ("out"/"err"); return it.
        AssertionError with the output tail on timeout or exit."""
        lines = self.out if stream == "out" else self.err
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for line in lines[seen:]:
                    if rx.search(line):
                        return line
                seen = len(lines)
                exited = self.proc.poll() is not None and not any(
                    t.is_alive() for t in self._threads)
                left = deadline - time.monotonic()
                if left <= 0 or exited:
                    raise AssertionError(f"{self.name}: no {stream} line matching {pattern!r} "
                                         f"within {timeout_s} s (exit {self.proc.poll()})\n"
                                         f"{self.tail()}")
                self._cond.wait(min(left, 0.1))

    def wait(self, timeout_s: float = 120.0) -> int:
        """Wait for exit and for the output to be read; return the exit code."""
        try:
            rc = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.name}: still running after {timeout_s} s\n"
                                 f"{self.tail()}") from None
        for t in self._threads:
            t.join(timeout=5)
        return rc

    def kill(self) -> None:
        """SIGKILL and reap."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)
        for t in self._threads:
            t.join(timeout=5)

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout_s``; return the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        for t in self._threads:
            t.join(timeout=5)
        return self.proc.returncode

    def tail(self, n: int = 25) -> str:
        with self._cond:
            out = "\n".join(self.out[-n:])
            err = "\n".join(self.err[-n:])
        return f"--- {self.name} stdout:\n{out}\n--- {self.name} stderr:\n{err}"


@contextlib.contextmanager
def processes() -> Iterator[list[Proc]]:
    """A list to append :class:`Proc` objects to; on exit every one still running is stopped
    (SIGTERM, then SIGKILL) and reaped, even when the body raised."""
    procs: list[Proc] = []
    try:
        yield procs
    finally:
        for p in reversed(procs):
            with contextlib.suppress(Exception):
                p.stop(timeout_s=5)


def journal_readings(path: Path | str, mission: str) -> dict[str, int]:
    """Request id -> number of readings journaled by the edge for ``mission``."""
    from edge.journal import read_records
    from protocol.messages import decode

    out: dict[str, int] = {}
    for rec in read_records(path):
        if rec.get("t") == "answer" and rec.get("kind") == "reading":
            msg = decode(rec["msg"])
            if msg.mission == mission:
                out[rec["rid"]] = out.get(rec["rid"], 0) + 1
    return out


def log_request_ids(path: Path | str) -> list[str]:
    """Request ids of the readings of a mission log, in order."""
    from ground.logs.reader import read_readings

    return [r.get("extras", {}).get("request_id") for r in read_readings(path)]


def exactly_once(journal: Path | str, log: Path | str, mission: str,
                 expected: int | None = None) -> list[str]:
    """Assert no reading was lost or duplicated: every journaled reading of ``mission`` was
    taken once and is in the mission log once, in request-id order, and vice versa.  Returns
    the request ids (made with the request nonce kept in the log's context)."""
    from ground.logs.reader import load_mission
    from protocol.keys import request_id

    j = journal_readings(journal, mission)
    ids = log_request_ids(log)
    nonce = load_mission(log).context.get("request_nonce", "")
    assert all(n == 1 for n in j.values()), f"readings taken twice: {j}"
    assert len(ids) == len(set(ids)), f"reading counted twice in the log: {ids}"
    assert ids == [request_id(mission, i, nonce=nonce) for i in range(len(ids))], ids
    assert set(ids) == set(j), f"log {sorted(set(ids) ^ set(j))} differ from the journal"
    if expected is not None:
        assert len(ids) == expected, f"{len(ids)} readings, expected {expected}"
    return ids


def progress_lines(lines: Sequence[str]) -> list[str]:
    """Progress lines of a mission's stderr with their timing column removed."""
    rx = re.compile(r"\[\s*\d+ readings\]")
    return [re.sub(r"\| [0-9.]+ s$", "|", ln) for ln in lines if rx.match(ln)]
