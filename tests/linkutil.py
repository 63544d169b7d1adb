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

``emulated_link`` takes the arguments of :class:`sim.link.emulator.LinkEmulator` (times in seconds,
loss
as a fraction, rates in bytes/s).  :class:`HostProcess` starts a command in a host namespace and
collects its stdout/stderr lines in background threads, so a test can wait for a line without
blocking on a pipe, and reports the tail of the output when something goes wrong.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from runtimeutil import Proc

from sim.link import netns
from sim.link.emulator import PREFIX, LinkEmulator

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


class HostProcess(Proc):
    """A :class:`runtimeutil.Proc` started in host namespace ``host`` of ``link``.

    ``argv`` runs with ``env`` (default :func:`host_env`).  Lines are in :attr:`stdout_lines`
    and :attr:`stderr_lines` as they arrive.  The link's teardown kills the process if the test
    does not stop it.
    """

    def __init__(
        self, link: LinkEmulator, host: str, argv: Sequence[str], env: dict[str, str] | None = None,
        name: str | None = None,
    ) -> None:
        self.host = host
        super().__init__(name or f"{host}:{Path(str(argv[0])).name}", argv,
                         popen=functools.partial(link.popen, host),
                         environ=env if env is not None else host_env())

    @property
    def stdout_lines(self) -> list[str]:
        return self.out

    @property
    def stderr_lines(self) -> list[str]:
        return self.err
