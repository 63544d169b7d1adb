"""The default ``ii mission``: router, edge and ground as separate processes on loopback.

:func:`run_orchestrated` picks a free TCP port on 127.0.0.1, starts

1. a Zenoh router (``python -m ground.cli.router --listen tcp/127.0.0.1:PORT``) and waits for
   its ``router ready`` line,
2. the edge with a simulated arm (``python -m edge --mode client ...``) over the mission's scene,
   noise, levels and seed, with a fresh journal in a temporary directory, and
3. the ground (``python -m ground ground --mode client --mission-config mission.json ...``),
   handed the :class:`ground.mission.config.MissionConfig` itself as JSON in the run directory
   (:func:`write_mission_config`, read back with ``MissionConfig.from_dict``) and the output
   options (:func:`output_argv`),

With ``driver="nxt-emulator"`` the edge runs the real LEGO NXT driver (``--driver nxt``) over
an emulated brick: the launcher first starts ``python -m sim.nxt`` (the brick emulator over the
mission's scene, seed and noise, on a free loopback port; :func:`emulator_argv`), runs
``python -m edge --driver nxt ... calibrate`` against it (the light levels, over the emulator's
reference patches, into the run directory's driver config), then starts the edge with
``--driver nxt --nxt-server 127.0.0.1:PORT`` (:func:`nxt_edge_argv`).

It then waits for the ground; its stdout and stderr are this process's, so what is printed (scene
line, progress, report, ``summary:``, ``mission log:``) is what ``ii mission --inproc`` prints.
Edge and router output goes to files in the run directory and is shown only on failure (not
for a usage error of the ground, exit code 2: its one line says it all).  The ground's error
lines start with ``ii mission:`` (its hidden ``--prog-name``).
Finally edge and router get SIGTERM (SIGKILL after a grace period), every process is waited for,
and the temporary directory is removed: nothing is left running and exit does not hang.
Children also get SIGTERM if this process dies (``PR_SET_PDEATHSIG``).

Times in seconds.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from ground.mission.config import MissionConfig
from ground.views.outputs import EXIT_NOT_CONVERGED, OutputConfig
from protocol.session import free_port

PYTHON = sys.executable
READY_TIMEOUT_S = 60.0
STOP_GRACE_S = 5.0


def _set_pdeathsig() -> None:  # runs in the child between fork and exec
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def router_argv(listen: str) -> list[str]:
    """``ii router`` (as ``python -m ground.cli.router``) listening on ``listen``."""
    return [PYTHON, "-m", "ground.cli.router", "--listen", listen]


def child_env() -> dict[str, str]:
    """Environment of the child processes: this repository importable, unbuffered output, no
    ``ZENOH_CONFIG`` (a deployment's config is not for the private loopback mission)."""
    env = dict(os.environ)
    env.pop("ZENOH_CONFIG", None)  # the processes of `ii mission` talk on their own loopback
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


def scene_arg(scene: Mapping[str, Any]) -> str:
    """``--scene`` text of a scene description (:meth:`sim.scene.Scene.describe`, exact
    floats)."""
    return f"{scene['shape']}:" + ",".join(_fmt(v) for v in scene["params"].values())


def write_mission_config(config: MissionConfig, path: Path) -> Path:
    """Write ``config`` as the JSON of :meth:`MissionConfig.to_dict` to ``path``, for the ground
    child's ``--mission-config``; returns ``path``.  Raises ``ValueError`` if the file would not
    give back ``config`` (:meth:`MissionConfig.from_dict`: e.g. a custom workspace)."""
    text = json.dumps(config.to_dict(), indent=2, allow_nan=False) + "\n"
    if MissionConfig.from_dict(json.loads(text)) != config:
        raise ValueError("launcher: the mission config does not survive its JSON form "
                         "(a custom workspace or cost term?)")
    path = Path(path)
    path.write_text(text)
    return path


def output_argv(outputs: OutputConfig) -> list[str]:
    """``ii ground`` options for ``outputs`` (those that differ from the defaults)."""
    d = OutputConfig()
    out: list[str] = []
    if outputs.summary is not None:
        out += ["--summary", str(outputs.summary)]
    if outputs.plot_dir is not None:
        out += ["--plot", str(outputs.plot_dir)]
    if outputs.plot_combined:
        out.append("--plot-combined")
    if outputs.plot_steps is not None:
        out += ["--plot-steps", ",".join(str(int(n)) for n in outputs.plot_steps)]
    if not outputs.progress:
        out.append("--quiet")
    if outputs.strict:
        out.append("--strict")
    if outputs.log_path is not None:
        out += ["--log", str(outputs.log_path)]
    if outputs.log_dir != d.log_dir:
        out += ["--log-dir", str(outputs.log_dir)]
    if not outputs.write_log:
        out.append("--no-log")
    if outputs.foxglove:
        out.append("--foxglove")
    if outputs.foxglove_host != d.foxglove_host:
        out += ["--foxglove-host", outputs.foxglove_host]
    if outputs.foxglove_port != d.foxglove_port:
        out += ["--foxglove-port", str(int(outputs.foxglove_port))]
    if outputs.foxglove_wait_s != d.foxglove_wait_s:
        out += ["--foxglove-wait", _fmt(outputs.foxglove_wait_s)]
    if outputs.foxglove_linger_s != d.foxglove_linger_s:
        out += ["--foxglove-linger", _fmt(outputs.foxglove_linger_s)]
    return out


def edge_argv(config: MissionConfig, *, instrument: str, journal: Path,
              zenoh_opts: Sequence[str] = (), extra: Sequence[str] = ()) -> list[str]:
    """``python -m edge`` with a simulated arm over the scene, noise, levels, footprint
    (the scene's ``psf_width``, FWHM cm) and seed of ``config`` (whose ``scene`` must be set;
    ``config.levels`` are the simulated truth, whatever ``config.sensor`` believes)."""
    if config.scene is None:
        raise ValueError("launcher: the mission config names no scene for the simulated edge")
    lv = config.levels
    psf = float(config.scene.get("psf_width", 0.0) or 0.0)
    return [
        PYTHON, "-m", "edge", *zenoh_opts, "--instrument", instrument,
        "--journal", str(journal), "--scene", scene_arg(config.scene),
        "--seed", str(config.seed), "--noise", _fmt(lv.sigma),
        "--levels", f"{_fmt(lv.d_white)},{_fmt(lv.d_black)}", "--psf", _fmt(psf),
        "--log-level", "WARNING", *extra,
    ]


DRIVERS = ("sim", "nxt-emulator")
"""What ``ii mission --driver`` may run the edge with."""
CALIBRATE_TIMEOUT_S = 120.0


def emulator_argv(config: MissionConfig, *, speed: float = 1.0) -> list[str]:
    """``python -m sim.nxt``: an emulated NXT brick over the scene, seed and noise of
    ``config`` (noise in white-black contrasts), motors ``speed`` times faster than real time,
    on free loopback ports."""
    if config.scene is None:
        raise ValueError("launcher: the mission config names no scene for the emulated brick")
    lv = config.levels
    contrast = abs(lv.d_white - lv.d_black)
    return [
        PYTHON, "-m", "sim.nxt", "--port", "0", "--control-port", "0",
        "--scene", scene_arg(config.scene), "--seed", str(config.seed),
        "--noise", _fmt(lv.sigma / contrast), "--speed", _fmt(speed), "--log-level", "WARNING",
    ]


def parse_emulator_ready(line: str) -> dict[str, str]:
    """The ``key=value`` fields of the emulator's ``nxt emulator ready ...`` line."""
    return dict(w.split("=", 1) for w in line.split() if "=" in w)


def nxt_edge_argv(config: MissionConfig, *, instrument: str, server: str, driver_config: Path,
                  journal: Path | None = None, zenoh_opts: Sequence[str] = (),
                  extra: Sequence[str] = ()) -> list[str]:
    """``python -m edge --driver nxt`` through the socket backend at ``server`` (HOST:PORT),
    with the light calibration in ``driver_config`` and the levels of ``config``; without
    ``journal`` (calibration) no Zenoh options are used."""
    lv = config.levels
    argv = [PYTHON, "-m", "edge", *zenoh_opts, "--instrument", instrument, "--driver", "nxt",
            "--nxt-server", server, "--driver-config", str(driver_config),
            "--levels", f"{_fmt(lv.d_white)},{_fmt(lv.d_black)}", "--log-level", "WARNING"]
    if journal is not None:
        argv += ["--journal", str(journal)]
    return argv + list(extra)


def _start_emulator(config: MissionConfig, run_dir: Path, instrument: str, speed: float,
                    children: list[Child]) -> tuple[str, Path]:
    """Start the emulated brick and calibrate the light sensor against it; returns the brick's
    HOST:PORT and the driver config path.  RuntimeError on failure."""
    emu = Child("emulator", emulator_argv(config, speed=speed), run_dir / "emulator.log")
    children.append(emu)
    ready = parse_emulator_ready(emu.wait_line("nxt emulator ready", READY_TIMEOUT_S))
    server = f"127.0.0.1:{ready['port']}"
    driver_config = run_dir / "nxt.json"
    refs = []
    for name in ("white", "black"):
        if name in ready:
            refs.append(f"--reference-{name}={ready[name]}")
    argv = nxt_edge_argv(config, instrument=instrument, server=server,
                         driver_config=driver_config, extra=[*refs, "calibrate"])
    log_path = run_dir / "calibrate.log"
    with open(log_path, "w") as out:
        try:
            proc = subprocess.run(argv, stdin=subprocess.DEVNULL, stdout=out,
                                  stderr=subprocess.STDOUT, env=child_env(),
                                  timeout=CALIBRATE_TIMEOUT_S, check=False)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"calibration against the emulated brick took more than "
                               f"{CALIBRATE_TIMEOUT_S:.0f} s") from None
    if proc.returncode != 0:
        raise RuntimeError("calibration against the emulated brick failed:\n"
                           + log_path.read_text(errors="replace")[-2000:])
    return server, driver_config


def ground_argv(config_path: Path, outputs: OutputConfig, *, instrument: str,
                zenoh_opts: Sequence[str] = (), extra: Sequence[str] = ()) -> list[str]:
    """``ii ground`` (as ``python -m ground ground``) running the mission of the
    :func:`write_mission_config` file ``config_path`` with ``outputs``."""
    return [
        PYTHON, "-m", "ground", "ground", *zenoh_opts, "--instrument", instrument,
        "--mission-config", str(config_path), "--prog-name", "ii mission",
        *output_argv(outputs), *extra,
    ]


def run_orchestrated(config: MissionConfig, outputs: OutputConfig, *, instrument: str = "sim",
                     ground_extra: Sequence[str] = (), edge_extra: Sequence[str] = (),
                     keep_dir: Path | None = None, driver: str = "sim",
                     emulator_speed: float = 1.0) -> int:
    """Run the mission ``config`` (whose ``scene`` is the simulated edge's) through router,
    edge and ground processes on loopback, writing ``outputs``; return the ground's exit code
    (2 for a config that cannot be handed over, 1 on a failure of the runtime).  The ground gets
    ``config`` as a JSON file in the run directory (:func:`write_mission_config`).
    ``ground_extra``/``edge_extra``: more options for those processes; ``keep_dir``: run
    directory to keep (edge journal, process logs, mission config) instead of a temporary one.
    ``driver``: ``sim`` (the simulated arm) or ``nxt-emulator`` (the NXT driver over an emulated
    brick whose motors run ``emulator_speed`` times faster than real time).
    """
    if driver not in DRIVERS:
        print(f"ii mission: unknown driver {driver!r} ({', '.join(DRIVERS)})", file=sys.stderr)
        return 2
    if not emulator_speed > 0:
        print(f"ii mission: the emulator speed must be > 0, got {emulator_speed}",
              file=sys.stderr)
        return 2
    if config.scene is None:
        print("ii mission: the mission config names no scene for the simulated edge",
              file=sys.stderr)
        return 2
    with contextlib.ExitStack() as stack:
        if keep_dir is None:
            run_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ii-mission-")))
        else:
            run_dir = Path(keep_dir)
            run_dir.mkdir(parents=True, exist_ok=True)
        try:  # before anything starts
            config_path = write_mission_config(config, run_dir / "mission.json")
        except ValueError as exc:
            print(f"ii mission: {exc}", file=sys.stderr)
            return 2
        children: list[Child] = []
        failed = False
        try:
            router = None
            for _attempt in range(3):  # the free port may be taken before the router binds it
                port = free_port()
                endpoint = f"tcp/127.0.0.1:{port}"
                router = Child("router", router_argv(endpoint), run_dir / "router.log")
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
            if driver == "nxt-emulator":
                server, driver_config = _start_emulator(config, run_dir, instrument,
                                                        emulator_speed, children)
                argv = nxt_edge_argv(config, instrument=instrument, server=server,
                                     driver_config=driver_config,
                                     journal=run_dir / "edge.journal", zenoh_opts=zenoh_opts,
                                     extra=edge_extra)
            else:
                argv = edge_argv(config, instrument=instrument, journal=run_dir / "edge.journal",
                                 zenoh_opts=zenoh_opts, extra=edge_extra)
            edge = Child("edge", argv, run_dir / "edge.log")
            children.append(edge)
            ground_cmd = ground_argv(config_path, outputs, instrument=instrument,
                                     zenoh_opts=zenoh_opts, extra=ground_extra)
            # the ground starts at once: it waits for the edge's liveliness token itself
            ground = Child("ground", ground_cmd, None, passthrough=True)
            children.append(ground)
            while ground.alive():
                for c in children[:-1]:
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
            # 2: a usage error, said in one line; 3: not converged (--strict), the mission ran
            failed = failed or code not in (0, 2, EXIT_NOT_CONVERGED)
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


__all__ = ["DRIVERS", "Child", "child_env", "edge_argv", "emulator_argv", "ground_argv",
           "nxt_edge_argv", "output_argv", "parse_emulator_ready", "router_argv",
           "run_orchestrated", "scene_arg", "write_mission_config"]
