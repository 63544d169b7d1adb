"""The default ``ii mission``: router, edge and ground as separate processes on loopback.

:func:`run_orchestrated` picks a free TCP port on 127.0.0.1, starts

1. a Zenoh router (``python -m ground.remote.router --listen tcp/127.0.0.1:PORT``) and waits for its
   ``router ready`` line,
2. the edge with a simulated arm (``python -m edge --mode client ...``) over the mission's scene,
   noise, levels and seed, with a fresh journal in a temporary directory, and
3. the ground (``python -m ground ground --mode client ...``) with the same mission options,

then waits for the ground; its stdout and stderr are this process's, so what is printed (scene
line, progress, report, ``summary:``, ``mission log:``) is what ``ii mission --inproc`` prints.
Edge and router output goes to files in the run directory and is shown only on failure.
Finally edge and router get SIGTERM (SIGKILL after a grace period), every process is waited for,
and the temporary directory is removed: nothing is left running and exit does not hang.
Children also get SIGTERM if this process dies (``PR_SET_PDEATHSIG``).

Times in seconds.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

PYTHON = sys.executable
READY_TIMEOUT_S = 60.0
STOP_GRACE_S = 5.0


def _set_pdeathsig() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def child_env() -> dict[str, str]:
    """Environment of the child processes: this repository importable, unbuffered output."""
    env = dict(os.environ)
    repo = str(Path(__file__).resolve().parents[2])
    old = env.get("PYTHONPATH")
    env["PYTHONPATH"] = repo + (os.pathsep + old if old else "")
    env["PYTHONUNBUFFERED"] = "1"
    return env


class Child:
    """A child process whose stdout lines are watched (for ``ready`` lines) and copied to a
    file (or passed through when ``passthrough``)."""

    def __init__(self, name: str, argv: Sequence[str], log_path: Path | None,
                 passthrough: bool = False, env: dict[str, str] | None = None) -> None:
        self.name = name
        self.argv = [str(a) for a in argv]
        self.log_path = log_path
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._log: IO[str] | None = None
        if passthrough:
            self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL,
                                         env=env or child_env(), preexec_fn=_set_pdeathsig)
            self._thread = None
            return
        assert log_path is not None
        self._log = open(log_path, "w", buffering=1)  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=self._log,
            text=True, bufsize=1, env=env or child_env(), preexec_fn=_set_pdeathsig)
        self._thread = threading.Thread(target=self._pump, name=f"pump-{name}", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                if self._log is not None and not self._log.closed:
                    self._log.write(line)
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_line(self, prefix: str, timeout_s: float) -> str:
        """Wait for a stdout line starting with ``prefix``; RuntimeError on exit or timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines:
                    if line.startswith(prefix):
                        return line
                if self.proc.poll() is not None and (self._thread is None
                                                     or not self._thread.is_alive()):
                    raise RuntimeError(f"{self.name} exited with code {self.proc.returncode} "
                                       f"before '{prefix}'")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RuntimeError(f"{self.name}: no '{prefix}' line within {timeout_s:.0f} s")
                self._cond.wait(min(left, 0.2))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, grace_s: float = STOP_GRACE_S) -> int | None:
        """SIGTERM, then SIGKILL after ``grace_s``; wait; close the log; return the exit code."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    self.proc.kill()
                self.proc.wait(timeout=10)
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._cond:
            if self._log is not None and not self._log.closed:
                self._log.close()
        return self.proc.returncode

    def tail(self, n: int = 20) -> str:
        """Last ``n`` lines of the child's log file."""
        if self.log_path is None or not self.log_path.exists():
            return ""
        lines = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(f"  {self.name}| {line}" for line in lines[-n:])


def _fmt(v: float) -> str:
    return repr(float(v))


def scene_arg(scene: Any) -> str:
    """``--scene`` text of a :class:`sim.scene.Scene` (exact floats)."""
    d = scene.describe()
    return f"{d['shape']}:" + ",".join(_fmt(v) for v in d["params"].values())


def mission_argv(args: argparse.Namespace, parser: argparse.ArgumentParser,
                 skip: Sequence[str] = ("inproc",)) -> list[str]:
    """Re-create the command-line options of ``args`` for the options of ``parser`` (only those
    that differ from their default; ``--scene`` and ``--levels`` formatted back)."""
    out: list[str] = []
    for action in parser._actions:  # noqa: SLF001 - argparse has no public iterator
        if not action.option_strings or action.dest in skip or action.dest == "help":
            continue
        if not hasattr(args, action.dest):
            continue
        value = getattr(args, action.dest)
        if value == action.default or value is None:
            continue
        flag = action.option_strings[-1] if action.option_strings[-1].startswith("--") \
            else action.option_strings[0]
        if isinstance(action, argparse._StoreTrueAction):  # noqa: SLF001
            if value:
                out.append(flag)
            continue
        if action.dest == "scene":
            kind, values = value
            out += [flag, f"{kind}:" + ",".join(_fmt(v) for v in values)]
        elif action.dest == "levels":
            out += [flag, ",".join(_fmt(v) for v in value)]
        elif isinstance(value, list):
            for v in value:
                out += [flag, str(v)]
        else:
            out += [flag, str(value)]
    return out


def _mission_parser() -> argparse.ArgumentParser:
    from ground.cli.mission import add_mission_arguments

    p = argparse.ArgumentParser(add_help=False)
    add_mission_arguments(p)
    return p


def run_orchestrated(args: argparse.Namespace, *, instrument: str = "sim",
                     ground_extra: Sequence[str] = (), edge_extra: Sequence[str] = (),
                     keep_dir: Path | None = None) -> int:
    """Run the mission of ``args`` (``ii mission`` options) through router, edge and ground
    processes on loopback; return the ground's exit code (2 for bad options, 1 on a failure of
    the runtime).  ``ground_extra``/``edge_extra``: more options for those processes;
    ``keep_dir``: run directory to keep (edge journal, process logs) instead of a temporary one.
    """
    from ground.cli.mission import make_config, make_scene
    from protocol.session import free_port

    try:
        scene = make_scene(args)
        make_config(args, scene)  # validate the options here, before starting anything
    except ValueError as exc:
        print(f"ii mission: {exc}", file=sys.stderr)
        return 2
    levels = ",".join(_fmt(v) for v in args.levels)
    with contextlib.ExitStack() as stack:
        if keep_dir is None:
            run_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ii-mission-")))
        else:
            run_dir = Path(keep_dir)
            run_dir.mkdir(parents=True, exist_ok=True)
        children: list[Child] = []
        failed = False
        try:
            router = None
            for _attempt in range(3):  # the free port may be taken before the router binds it
                port = free_port()
                endpoint = f"tcp/127.0.0.1:{port}"
                router = Child("router",
                               [PYTHON, "-m", "ground.remote.router", "--listen", endpoint],
                               run_dir / "router.log")
                try:
                    router.wait_line("router ready", READY_TIMEOUT_S)
                    break
                except RuntimeError:
                    router.stop()
                    router = None
            if router is None:
                print("ii mission: could not start the zenoh router", file=sys.stderr)
                return 1
            children.append(router)
            zenoh_opts = ["--mode", "client", "--connect", endpoint, "--connect-timeout", "-1"]
            edge = Child("edge", [
                PYTHON, "-m", "edge", *zenoh_opts, "--instrument", instrument,
                "--journal", str(run_dir / "edge.journal"), "--scene", scene_arg(scene),
                "--seed", str(args.seed), "--noise", _fmt(args.noise), "--levels", levels,
                "--log-level", "WARNING", *edge_extra,
            ], run_dir / "edge.log")
            children.append(edge)
            ground_argv = [
                PYTHON, "-m", "ground", "ground", *zenoh_opts, "--instrument", instrument,
                *mission_argv(args, _mission_parser()), *ground_extra,
            ]
            if args.scene is None:
                ground_argv += ["--scene", scene_arg(scene)]
            # the ground starts at once: it waits for the edge's liveliness token itself
            ground = Child("ground", ground_argv, None, passthrough=True)
            children.append(ground)
            while ground.alive():
                for c in (router, edge):
                    if not c.alive():
                        failed = True
                        print(f"ii mission: the {c.name} process exited early (code "
                              f"{c.proc.returncode}); stopping", file=sys.stderr)
                        ground.stop()
                        break
                if failed:
                    break
                try:
                    ground.proc.wait(timeout=0.2)
                except subprocess.TimeoutExpired:
                    pass
            code = ground.proc.returncode if not failed else 1
            if code is None:
                code = 1
            failed = failed or code != 0
            return int(code)
        except RuntimeError as exc:
            failed = True
            print(f"ii mission: {exc}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            failed = True
            print("ii mission: interrupted", file=sys.stderr)
            return 130
        finally:
            for c in reversed(children):
                c.stop()
            if failed:
                for c in children:
                    t = c.tail()
                    if t:
                        print(f"--- {c.name} log ({c.log_path}):\n{t}", file=sys.stderr)
    return 1  # pragma: no cover - unreachable


__all__ = ["Child", "child_env", "mission_argv", "run_orchestrated", "scene_arg"]
