"""Helpers for tests that run processes over an emulated link (``@pytest.mark.link``, root only).

Import from a test module (pytest puts ``tests/`` on ``sys.path``)::

    from linkutil import HostProcess, emulated_link, python_argv

    @pytest.mark.link
    def test_something():
        with emulated_link(delay_s=0.25, loss=0.1) as link:        # ground 10.77.0.1, edge .2
            router = HostProcess(link, "ground", python_argv(ROUTER_CODE, link.addr("ground")))
            router.wait_for("ready", timeout_s=10)
            ...
            link.outage(10.0)                                       # or link.cut() / restore()
        # here: every process started in the namespaces is dead, the namespaces are gone,
        # and emulated_link has asserted it (also when the body raised)

``emulated_link`` takes the arguments of :class:`sim.link.LinkEmulator` (times in seconds, loss
as a fraction, rates in bytes/s).  :class:`HostProcess` starts a command in a host namespace and
collects its stdout/stderr lines in background threads, so a test can wait for a line without
blocking on a pipe, and reports the tail of the output when something goes wrong.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sim import netns
from sim.link import PREFIX, LinkEmulator

REPO = Path(__file__).resolve().parent.parent
PYTHON = sys.executable


def python_argv(code: str, *args: Any) -> list[str]:
    """``[python, -c, code, *args]`` with the test interpreter (sys.argv[1:] = args)."""
    return [PYTHON, "-c", code, *map(str, args)]


def host_env(**extra: str) -> dict[str, str]:
    """Environment for processes in the namespaces: the repository importable, output
    unbuffered, plus ``extra``."""
    env = dict(os.environ)
    old = env.get("PYTHONPATH")
    env["PYTHONPATH"] = str(REPO) + (os.pathsep + old if old else "")
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def leftovers(link: LinkEmulator) -> list[str]:
    """What of ``link`` still exists: its namespaces, live processes it started, its forwarder,
    its runtime directory."""
    left = link.leftovers()
    left += [f"namespace {n}" for n in netns.list_netns(f"{PREFIX}-{link.name}-")
             if f"namespace {n}" not in left]
    if link.state_dir.exists():
        left.append(f"runtime dir {link.state_dir}")
    return left


@contextmanager
def emulated_link(*args: Any, **kwargs: Any) -> Iterator[LinkEmulator]:
    """A started :class:`LinkEmulator` (same arguments); on exit, even when the body raised,
    tear it down and assert that nothing of it is left."""
    link = LinkEmulator(*args, **kwargs)
    try:
        with link:
            yield link
    finally:
        left = leftovers(link)
        assert not left, f"link {link.name} left behind: {left}"


class HostProcess:
    """A process in a host namespace of ``link`` whose output lines are collected.

    ``argv`` runs with ``env`` (default :func:`host_env`).  Lines are in :attr:`stdout_lines`
    and :attr:`stderr_lines` as they arrive.  The link's teardown kills the process if the test
    does not stop it.
    """

    def __init__(
        self, link: LinkEmulator, host: str, argv: Sequence[str], env: dict[str, str] | None = None,
        name: str | None = None,
    ) -> None:
        self.host = host
        self.name = name or f"{host}:{Path(str(argv[0])).name}"
        self.argv = list(map(str, argv))
        self.stdout_lines: list[str] = []
        self.stderr_lines: list[str] = []
        self._cond = threading.Condition()
        self.proc = link.popen(host, self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, bufsize=1,
                               env=env if env is not None else host_env())
        self._threads = [
            threading.Thread(target=self._pump, args=(self.proc.stdout, self.stdout_lines),
                             daemon=True),
            threading.Thread(target=self._pump, args=(self.proc.stderr, self.stderr_lines),
                             daemon=True),
        ]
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
        """Process id (the command itself: ``ip netns exec`` execs it)."""
        return self.proc.pid

    def wait_for(self, pattern: str | Callable[[str], bool], timeout_s: float = 30.0) -> str:
        """Wait until a stdout line contains ``pattern`` (a regex) or satisfies it (a callable);
        return the line.  Raises AssertionError with the output tail on timeout or exit."""
        match = pattern if callable(pattern) else (lambda s: re.search(pattern, s) is not None)
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._cond:
            while True:
                for line in self.stdout_lines[seen:]:
                    if match(line):
                        return line
                seen = len(self.stdout_lines)
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._threads[0].is_alive()):
                    raise AssertionError(
                        f"{self.name}: no line matching {pattern!r} within {timeout_s} s "
                        f"(exit {self.proc.poll()}).\n{self.tail()}"
                    )
                self._cond.wait(min(left, 0.1))

    def wait(self, timeout_s: float = 30.0) -> int:
        """Wait for the process to exit and its output to be read; return its exit code."""
        rc = self.proc.wait(timeout=timeout_s)
        for t in self._threads:
            t.join(timeout=5)
        return rc

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout_s`` seconds; return the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        for t in self._threads:
            t.join(timeout=5)
        return self.proc.returncode

    def tail(self, n: int = 30) -> str:
        """Last ``n`` lines of stdout and stderr, for failure messages."""
        out = "\n".join(self.stdout_lines[-n:])
        err = "\n".join(self.stderr_lines[-n:])
        return f"--- {self.name} stdout:\n{out}\n--- {self.name} stderr:\n{err}"
