"""``ii router`` and ``ii ground``: the ground side of a mission over Zenoh.

``ii ground`` runs one mission per ``--instrument`` (a fleet: several at once, in threads, on one
Zenoh session), taking readings from each instrument's edge through
:class:`ground.remote.runtime.ZenohReadingSource`.  With one instrument its output is that of
``ii mission --inproc`` (scene line and progress on stderr, the report, ``summary:``,
``figures:`` and ``mission log:`` lines on stdout); with several, progress lines are prefixed
with ``[<instrument>]``.

Restart: ``--resume`` with ``--log PATH``: if PATH exists, the mission it holds is resumed (its
readings become the mission loop's ``prior_readings``; its mission id is reused, so pending
requests are re-asked with the same ids and answered from the edge's journal); else a new
mission starts there.  Lengths cm, angles degrees, times seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

log = logging.getLogger("ground.cli.runtime")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``ii router`` and ``ii ground``."""
    from ground.remote.router import add_router_arguments
    from ground.remote.router import run as run_router

    p = subparsers.add_parser(
        "router", help="run a Zenoh router (mesh routers with --connect: a router per site)",
        description="Run a Zenoh router in this process (mode router; default listen "
                    "tcp/127.0.0.1:7447). Prints 'router ready ...' once serving; SIGTERM or "
                    "SIGINT stop it cleanly.")
    add_router_arguments(p)
    p.set_defaults(func=run_router)

    g = subparsers.add_parser(
        "ground", help="run missions whose readings come from edges over Zenoh",
        description="Run the ground: one mission per --instrument, readings requested from that "
                    "instrument's edge over Zenoh (exactly once, retried through outages). "
                    "Lengths cm, angles degrees, times seconds.")
    add_ground_arguments(g)
    g.set_defaults(func=run_ground)


def add_ground_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``ii ground``: the mission's, the log's, Zenoh's and the runtime's."""
    from ground.cli.mission import add_mission_arguments
    from protocol.keys import DEFAULT_INSTRUMENT
    from protocol.session import add_zenoh_arguments

    add_mission_arguments(p)
    add_zenoh_arguments(p, default_mode="client")
    r = p.add_argument_group("runtime")
    r.add_argument("--instrument", action="append", metavar="NAME",
                   help=f"instrument to run a mission on (repeatable or comma-separated: a "
                        f"fleet; default {DEFAULT_INSTRUMENT})")
    r.add_argument("--mission-id", default=None, metavar="ID",
                   help="mission id (default: a new one; with several instruments "
                        "<ID>-<instrument>)")
    r.add_argument("--resume", action="store_true",
                   help="if the --log file exists, resume the mission it holds")
    r.add_argument("--retry", type=float, default=2.0, metavar="S",
                   help="seconds before a request is sent again (backs off to 8 s; default 2)")
    r.add_argument("--reading-timeout", type=float, default=600.0, metavar="S",
                   help="give up a reading after this many seconds (default 600)")
    r.add_argument("--edge-wait", type=float, default=30.0, metavar="S",
                   help="seconds to wait for the edge to appear before the first request")
    r.add_argument("--motion", choices=("home", "direct"), default="home",
                   help="arm motion per reading (default home, as in the paper)")
    r.add_argument("--stats", metavar="PATH.json", default=None,
                   help="write link statistics (requests, retries, latencies) here")
    r.add_argument("--log-level", default="WARNING", help="Python log level (default WARNING)")


def _instruments(args: argparse.Namespace) -> list[str]:
    from protocol.keys import DEFAULT_INSTRUMENT, validate_instrument

    names: list[str] = []
    for v in args.instrument or [DEFAULT_INSTRUMENT]:
        for n in str(v).split(","):
            n = n.strip()
            if n:
                validate_instrument(n)
                if n in names:
                    raise ValueError(f"--instrument: {n!r} given twice")
                names.append(n)
    return names


def _per_instrument(path: Any, instrument: str, fleet: bool) -> Any:
    """``path`` for ``instrument``: as is for one instrument, else ``stem.<instrument>.ext``
    (or ``{instrument}`` replaced)."""
    if path is None or not fleet:
        return path
    text = str(path)
    if "{instrument}" in text:
        return type(path)(text.replace("{instrument}", instrument)) if isinstance(
            path, Path) else text.replace("{instrument}", instrument)
    p = Path(text)
    out = p.with_name(f"{p.stem}.{instrument}{p.suffix}")
    return out if isinstance(path, Path) else str(out)


class _LinePrefixer(io.TextIOBase):
    """A text stream writing whole lines to ``stream`` with ``prefix`` (thread-safe)."""

    _lock = threading.Lock()

    def __init__(self, stream: TextIO, prefix: str) -> None:
        self.stream = stream
        self.prefix = prefix
        self._buf = ""

    def write(self, text: str) -> int:
        self._buf += text
        *lines, self._buf = self._buf.split("\n")
        if lines:
            with self._lock:
                for line in lines:
                    self.stream.write(f"{self.prefix}{line}\n")
                self.stream.flush()
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


@dataclasses.dataclass
class _Mission:
    """One instrument's mission in this ground process."""

    instrument: str
    args: argparse.Namespace
    out: TextIO
    err: TextIO
    source: Any = None
    result: Any = None
    error: BaseException | None = None
    exit_code: int = 0
    writer: Any = None
    outputs: Any = None
    scene: Any = None
    prior: list[dict] = dataclasses.field(default_factory=list)

    def close_outputs(self) -> None:
        """Close the source and the log/live view once (prints the log's path)."""
        if self.source is not None:
            self.source.close()
        outputs, self.outputs = self.outputs, None
        if outputs is not None:
            outputs.close()


def _scene_of(args: argparse.Namespace) -> Any:
    """The true scene when known (``--scene`` given: a simulated edge), else None."""
    from ground.cli.mission import make_scene

    return make_scene(args) if args.scene is not None else None


def _prepare(m: _Mission, session: Any) -> None:
    """Build config, log (new or resumed) and source of one mission."""
    from ground.cli.log import MissionOutputs
    from ground.cli.mission import make_config
    from ground.logs.missionlog import MissionLogWriter, new_mission_id
    from ground.remote.runtime import ZenohReadingSource

    args = m.args
    scene = _scene_of(args)
    m.scene = scene
    config = make_config(args, scene)
    prior: list[dict] = []
    log_path = Path(args.log) if args.log else None
    resuming = bool(args.resume and log_path is not None and log_path.exists())
    if args.resume and log_path is None and not args.no_log:
        raise ValueError("--resume needs --log PATH (the mission log to resume)")
    mission_id = args.mission_id
    if resuming:
        writer, old = MissionLogWriter.resume(log_path)  # type: ignore[arg-type]
        if mission_id and old.mission_id and mission_id != old.mission_id:
            writer.close()
            raise ValueError(f"--mission-id {mission_id} differs from the log's "
                             f"{old.mission_id}")
        mission_id = old.mission_id or mission_id
        prior = list(old.readings)
        m.writer = writer
        no_log = args.no_log
        args.no_log = True  # MissionOutputs: live view only; the resumed writer logs
        try:
            outputs = MissionOutputs(args, dataclasses.replace(config, mission_id=mission_id),
                                     scene)
        finally:
            args.no_log = no_log
        outputs.writer = writer
        outputs.observers.insert(0, writer)
        print(f"resuming mission {mission_id} from {log_path} ({len(prior)} readings)",
              file=m.err, flush=True)
    else:
        outputs = MissionOutputs(
            args, dataclasses.replace(config, mission_id=mission_id or new_mission_id()), scene,
            context={"source": "zenoh", "instrument": m.instrument})
        m.writer = outputs.writer
    m.outputs = outputs
    m.prior = prior
    writer = outputs.writer
    m.source = ZenohReadingSource(
        session, m.instrument, outputs.config.mission_id, start_index=len(prior),
        retry_s=args.retry, timeout_s=args.reading_timeout, edge_wait_s=args.edge_wait,
        motion=args.motion, sender=f"ground/{m.instrument}",
        protocol_log=None if writer is None else writer.log_protocol,
        event_log=None if writer is None else writer.log_event,
    )


def _run_one(m: _Mission) -> None:
    """Run one prepared mission to its end (result or error stored in ``m``)."""
    from ground.cli.mission import ProgressPrinter, report, scene_line, write_outputs
    from ground.mission.loop import StepRecorder, run_mission
    from ground.remote.runtime import LinkError

    args = m.args
    outputs = m.outputs
    config = outputs.config
    scene = m.scene
    try:
        if scene is not None:
            print(scene_line(scene), file=m.err, flush=True)
        recorder = StepRecorder()
        observers: list[Any] = [*outputs.observers, recorder]
        if not args.quiet:
            observers.append(ProgressPrinter(m.err))
        m.source.start()
        m.source.begin_mission(note=f"ground mission on {m.instrument}")
        result = run_mission(config, m.source, observers, prior_readings=m.prior)
        m.result = result
        m.source.end_mission()
        report(result, m.out)
        write_outputs(args, config, result, recorder.steps, scene, m.out)
    except LinkError as exc:
        m.error = exc
        m.exit_code = 1
        print(f"ii ground: {m.instrument}: {exc}", file=m.err, flush=True)
    except BaseException as exc:  # noqa: BLE001 - reported by the caller
        m.error = exc
        m.exit_code = 1
        if not isinstance(exc, KeyboardInterrupt | SystemExit):
            log.exception("%s: mission failed", m.instrument)
    finally:
        m.close_outputs()
        try:
            m.out.flush()
        except Exception:  # noqa: BLE001
            pass


def _stats(m: _Mission) -> dict[str, Any]:
    """Link statistics of one mission plus its readings count, wall and compute time (s)."""
    out: dict[str, Any] = {"mission_id": m.source.mission_id, **m.source.stats.to_dict()}
    r = m.result
    out["n_measurements"] = None if r is None else r.n_measurements
    out["prior_readings"] = len(m.prior)
    out["mission_wall_s"] = None if r is None else r.timing["wall_s"]
    out["compute_s"] = None if r is None else float(
        sum(r.timing["inference_s"]) + sum(r.timing["inquiry_s"]))
    return out


class _Terminated(SystemExit):
    """SIGTERM received."""


def run_ground(args: argparse.Namespace) -> int:
    """``ii ground``: run the missions, close everything; exit code (0 ok, 1 failed, 2 usage)."""
    import json

    import zenoh

    from protocol.session import config_from_args

    logging.basicConfig(level=str(args.log_level).upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if getattr(args, "inproc", False):
        print("ii ground: --inproc makes no sense here (use `ii mission --inproc`)",
              file=sys.stderr)
        return 2
    try:
        names = _instruments(args)
        fleet = len(names) > 1
        if args.connect_timeout is None and (args.mode or "client") == "client" \
                and not args.config:
            args.connect_timeout = -1.0  # a client waits for its router instead of failing
        cfg = config_from_args(args)
    except Exception as exc:  # ValueError, KeyExprError, zenoh errors from a config file
        print(f"ii ground: {exc}", file=sys.stderr)
        return 2
    missions: list[_Mission] = []
    for name in names:
        a = argparse.Namespace(**vars(args))
        a.log = _per_instrument(args.log, name, fleet)
        a.summary = _per_instrument(args.summary, name, fleet)
        a.plot = _per_instrument(args.plot, name, fleet)
        if fleet and args.mission_id:
            a.mission_id = f"{args.mission_id}-{name}"
        out: TextIO = _LinePrefixer(sys.stdout, f"[{name}] ") if fleet else sys.stdout
        err: TextIO = _LinePrefixer(sys.stderr, f"[{name}] ") if fleet else sys.stderr
        missions.append(_Mission(name, a, out, err))

    def on_term(signum: int, _frame: object) -> None:
        raise _Terminated(128 + signum)

    old = signal.signal(signal.SIGTERM, on_term)
    session = None
    code = 0
    try:
        try:
            session = zenoh.open(cfg)
        except Exception as exc:  # zenoh.ZError
            print(f"ii ground: cannot open the zenoh session: {exc}", file=sys.stderr)
            return 1
        for m in missions:
            try:
                _prepare(m, session)
            except (OSError, ValueError) as exc:
                print(f"ii ground: {m.instrument}: {exc}", file=sys.stderr)
                for done in missions:
                    done.close_outputs()
                return 2
        if not fleet:
            _run_one(missions[0])
        else:
            threads = [threading.Thread(target=_run_one, args=(m,), name=f"mission-{m.instrument}",
                                        daemon=True) for m in missions]
            for t in threads:
                t.start()
            for t in threads:
                while t.is_alive():
                    t.join(0.2)
        for m in missions:
            if m.error is not None and isinstance(m.error, SystemExit):
                raise m.error
        code = max((m.exit_code for m in missions), default=0)
        if args.stats:
            stats = {m.instrument: _stats(m) for m in missions if m.source is not None}
            Path(args.stats).write_text(json.dumps(stats, indent=2) + "\n")
    except _Terminated as exc:
        print("ii ground: terminated", file=sys.stderr)
        code = int(exc.code or 143)
    except KeyboardInterrupt:
        print("ii ground: interrupted", file=sys.stderr)
        code = 130
    finally:
        for m in missions:
            m.close_outputs()
        if session is not None:
            t0 = time.monotonic()
            session.close()
            log.debug("session closed in %.3f s", time.monotonic() - t0)
        signal.signal(signal.SIGTERM, old)
    return code
