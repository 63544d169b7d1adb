"""The ground process of a mission over Zenoh (what ``ii ground`` runs): :func:`run_ground`.

One mission per instrument of :class:`GroundRuntimeConfig` (a fleet: several at once, in
threads, on one Zenoh session), taking readings from each instrument's edge through
:class:`ground.remote.runtime.ZenohReadingSource`.  With one instrument its output is that of
``ii mission --inproc`` (scene line and progress on stderr, the report, ``summary:``,
``figures:`` and ``mission log:`` lines on stdout); with several, lines are prefixed with
``[<instrument>]`` and the log, summary and plot paths are made per instrument
(:func:`per_instrument`).

Restart: ``resume`` with ``OutputConfig.log_path``: if that file exists, the mission it holds is
resumed (its readings become the mission loop's ``prior_readings``; its mission id and request
nonce -- kept in the log's context as ``request_nonce`` -- are reused, so pending requests are
re-asked with the same ids and answered from the edge's journal); else a new mission starts
there.  Lengths cm, angles degrees, times seconds.

Failures end a mission with one line on stderr, ``ii ground: <instrument>: ...``: a final
rejection or a timeout (with the edge's last reason), or a mission log that cannot be written
(e.g. its disk is full: the line names the file; the log keeps every reading synced before, and
``--resume --log`` the same file goes on once there is space).
"""

from __future__ import annotations

import dataclasses
import errno
import io
import json
import logging
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import zenoh

from ground.logs.missionlog import new_mission_id
from ground.logs.writer import LogWriteError
from ground.mission.auto import run_mission
from ground.mission.config import MissionConfig
from ground.mission.loop import Mission, MissionResult, StepRecorder
from ground.records import (
    EDGE_WAIT_S,
    MODEL_AUTO,
    PLAN_COMPUTE_GUESS_S,
    PLAN_DEPTH_AUTO,
    PLAN_MAX_DEPTH,
    PLAN_MOVE_GUESS_S,
    PLAN_RIDE_OUT_S,
    PLAN_RTT_WAIT_S,
)
from ground.remote.runtime import LinkError, ZenohReadingSource
from ground.science.plan import choose_depth
from ground.views.console import ProgressPrinter, print_report, scene_line
from ground.views.outputs import (
    MissionOutputs,
    OutputConfig,
    resume_log,
    write_outputs,
)
from ground.views.outputs import exit_code as strict_exit_code
from protocol.keys import DEFAULT_INSTRUMENT, new_request_nonce, validate_instrument
from protocol.session import MAX_SESSIONS, ZenohOptions, config_from_options, zenoh_error_text

log = logging.getLogger("ground.remote.ground")

MOTIONS = ("home", "direct")


@dataclass(frozen=True)
class GroundRuntimeConfig:
    """How the ground process reaches its edges (the ``ii ground`` runtime and Zenoh options).

    instruments: instruments to run a mission on (several: a fleet, one mission each).
    mission_id: mission id (None: a new one; with several instruments ``<id>-<instrument>``).
    resume: if ``OutputConfig.log_path`` exists, resume the mission it holds.
    retry_s: seconds before a request is sent again (backs off to 8 s).
    reading_timeout_s: give up a reading after this many seconds.
    edge_wait_s: seconds to wait for the edge to appear; then the mission fails
        (:class:`ground.remote.runtime.LinkError` naming the instrument).
    motion: arm motion per reading, ``home`` (as in the paper) or ``direct``.
    stats_path: write link statistics (requests, retries, latencies) here as JSON.
    edge_lag: with a contingent plan (``MissionConfig.plan_depth`` > 1), hand the readings to
        the mission as soon as this many of a plan's walk are in (the edge walks on meanwhile
        and the next plan extends the surviving branch: the link is hidden); None: once the
        edge's walk has left the plan's tree (the edge then waits for the next plan; the same
        mission as ``ii mission --inproc`` with that plan depth).
    edge_sessions: Zenoh sessions of each edge taken as that edge's (``ii edge --sessions N``:
        redundant connections; 1: one, the default).
    zenoh: the Zenoh session's options.
    prog: the command named at the start of error lines (``ii mission`` for its ground).
    """

    instruments: tuple[str, ...] = (DEFAULT_INSTRUMENT,)
    mission_id: str | None = None
    resume: bool = False
    retry_s: float = 2.0
    reading_timeout_s: float = 600.0
    edge_wait_s: float = EDGE_WAIT_S
    motion: str = "home"
    stats_path: Path | None = None
    edge_lag: int | None = None
    edge_sessions: int = 1
    zenoh: ZenohOptions = ZenohOptions(mode="client")
    prog: str = "ii ground"

    def __post_init__(self) -> None:
        if not self.instruments:
            raise ValueError("ground: no instrument to run a mission on")
        for n in self.instruments:
            validate_instrument(n)
        if len(set(self.instruments)) != len(self.instruments):
            raise ValueError(f"ground: an instrument is named twice in {list(self.instruments)}")
        if self.edge_lag is not None and (isinstance(self.edge_lag, bool)
                                          or not isinstance(self.edge_lag, int)
                                          or self.edge_lag < 1):
            raise ValueError(f"ground: edge lag must be a whole number of readings >= 1, got "
                             f"{self.edge_lag!r}")
        if isinstance(self.edge_sessions, bool) or not isinstance(self.edge_sessions, int) \
                or not 1 <= self.edge_sessions <= MAX_SESSIONS:
            raise ValueError(f"ground: edge sessions must be a whole number within [1, "
                             f"{MAX_SESSIONS}], got {self.edge_sessions!r}")
        if self.motion not in MOTIONS:
            raise ValueError(f"ground: motion must be one of {', '.join(MOTIONS)}, got "
                             f"{self.motion!r}")

    @property
    def fleet(self) -> bool:
        """More than one instrument."""
        return len(self.instruments) > 1


def per_instrument(path: Path | None, instrument: str, fleet: bool) -> Path | None:
    """``path`` for ``instrument``: as is for one instrument, else with ``{instrument}``
    replaced, or else ``stem.<instrument>.ext``."""
    if path is None or not fleet:
        return path
    text = str(path)
    if "{instrument}" in text:
        return Path(text.replace("{instrument}", instrument))
    p = Path(text)
    return p.with_name(f"{p.stem}.{instrument}{p.suffix}")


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
    config: MissionConfig
    outputs: OutputConfig
    runtime: GroundRuntimeConfig
    mission_id: str | None
    out: TextIO
    err: TextIO
    source: Any = None
    result: Any = None
    error: BaseException | None = None
    exit_code: int = 0
    writer: Any = None
    opened: MissionOutputs | None = None
    prior: list[dict] = dataclasses.field(default_factory=list)
    nonce: str | None = None  # a pool mission's request nonce (None: a new one)
    sender: str | None = None  # the ground's name in its messages (the edge's lease holder)
    takeover: list[Any] | None = None  # readings already taken by another ground (a pool
    # worker taking over: fetched from the edge's journal), replayed before new requests
    fast_replay: bool = False  # replay them without their steps' inquiry (a takeover)
    context: dict[str, Any] = dataclasses.field(default_factory=dict)  # added to the log's

    def close_outputs(self) -> None:
        """Close the source and the log/live view once (prints the log's path)."""
        if self.source is not None:
            self.source.close()
        opened, self.opened = self.opened, None
        if opened is not None:
            opened.close()


def _prepare(m: _Mission, session: Any) -> None:
    """Open the log (new or resumed), the live view and the reading source of one mission."""
    config, outputs, runtime = m.config, m.outputs, m.runtime
    scene = config.scene
    prior: list[dict] = []
    log_path = outputs.log_path
    resuming = bool(runtime.resume and log_path is not None and log_path.exists())
    if runtime.resume and log_path is None and outputs.write_log:
        raise ValueError("--resume needs --log PATH (the mission log to resume)")
    mission_id = m.mission_id
    if resuming:
        writer, old = resume_log(log_path)  # type: ignore[arg-type]
        if mission_id and old.mission_id and mission_id != old.mission_id:
            writer.close()
            raise ValueError(f"--mission-id {mission_id} differs from the log's "
                             f"{old.mission_id}")
        mission_id = old.mission_id or mission_id
        prior = list(old.readings)
        nonce = old.context.get("request_nonce") if isinstance(old.context, dict) else None
        if not isinstance(nonce, str):
            # a log written before request ids had a nonce: go on with its predictable ids
            nonce = ""
            print(f"ii ground: {m.instrument}: {log_path} holds no request nonce (an older "
                  "log): resuming with its predictable request ids", file=m.err, flush=True)
        m.writer = writer
        opened = MissionOutputs(outputs, dataclasses.replace(config, mission_id=mission_id),
                                scene, writer=writer)
        print(f"resuming mission {mission_id} from {log_path} ({len(prior)} readings)",
              file=m.err, flush=True)
    else:
        nonce = m.nonce or new_request_nonce()
        prior = list(m.takeover or [])
        opened = MissionOutputs(
            outputs, dataclasses.replace(config, mission_id=mission_id or new_mission_id()),
            scene, context={"source": "zenoh", "instrument": m.instrument,
                            "request_nonce": nonce, **m.context})
        m.writer = opened.writer
    m.opened = opened
    m.prior = prior
    writer = opened.writer
    m.source = ZenohReadingSource(
        session, m.instrument, opened.config.mission_id, start_index=len(prior),
        retry_s=runtime.retry_s, timeout_s=runtime.reading_timeout_s,
        edge_wait_s=runtime.edge_wait_s, motion=runtime.motion,
        sender=m.sender or f"ground/{m.instrument}",
        nonce=nonce,
        protocol_log=None if writer is None else writer.log_protocol,
        event_log=None if writer is None else writer.log_event,
        notice=lambda text: print(f"ii ground: {m.instrument}: {text}", file=m.err, flush=True),
        edge_sessions=runtime.edge_sessions,
    )


def _run_one(m: _Mission) -> None:
    """Run one prepared mission to its end (result or error stored in ``m``)."""
    assert m.opened is not None
    opened = m.opened
    config = opened.config
    scene = config.scene
    try:
        if scene is not None:
            print(scene_line(scene), file=m.err, flush=True)
        recorder = StepRecorder()
        observers: list[Any] = [*opened.observers, recorder]
        printer = ProgressPrinter(m.err) if m.outputs.progress else None
        if printer is not None:
            observers.append(printer)
        m.source.start()
        m.source.begin_mission(note=f"ground mission on {m.instrument}")
        try:
            if config.plan_depth != 1 and config.model != MODEL_AUTO:
                result = run_remote_planned(config, m.source, observers, prior_readings=m.prior,
                                            edge_lag=m.runtime.edge_lag)
            else:
                result = run_mission(config, m.source, observers, prior_readings=m.prior,
                                     fast_replay=m.fast_replay)
        finally:  # a failure's line starts on a line of its own
            if printer is not None:
                printer.close()
        m.result = result
        m.source.end_mission()
        print_report(result, m.out)
        write_outputs(m.outputs, config, result, recorder.steps, scene, m.out)
        m.exit_code = strict_exit_code(result, m.outputs)
    except LinkError as exc:
        m.error = exc
        m.exit_code = 1
        print(f"{m.runtime.prog}: {m.instrument}: {exc}", file=m.err, flush=True)
    except LogWriteError as exc:
        m.error = exc
        m.exit_code = 1
        print(f"{m.runtime.prog}: {m.instrument}: {exc}; {exc.readings} reading(s) kept: free "
              f"space, then go on with --resume --log {exc.path}", file=m.err, flush=True)
    except OSError as exc:  # the summary or a figure (the log's errors are LogWriteError)
        m.error = exc
        m.exit_code = 1
        print(f"{m.runtime.prog}: {m.instrument}: {_os_error(exc)}", file=m.err, flush=True)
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


def run_remote_planned(config: MissionConfig, source: ZenohReadingSource,
                       observers: list[Any], *, prior_readings: list[dict],
                       edge_lag: int | None = None) -> MissionResult:
    """The mission with contingent plans against a remote edge: each plan of
    :meth:`ground.mission.loop.Mission.plan` goes to the edge
    (:meth:`~ground.remote.runtime.ZenohReadingSource.walk_plan`) and the readings of its walk
    come back to :meth:`~ground.mission.loop.Mission.tell_planned` (the loop of
    :func:`ground.mission.loop.run_planned`, the edge being the real one).

    The mission waits first (up to :data:`~ground.records.PLAN_RTT_WAIT_S`) for a measured round
    trip (:meth:`~ground.remote.runtime.ZenohReadingSource.wait_round_trip`: the edge's status
    answering ``begin_mission``, or an answered catch-up query).
    ``plan_depth="auto"``: the first plan's depth is :func:`choose_depth` of that round trip,
    :data:`~ground.records.PLAN_MOVE_GUESS_S` and :data:`~ground.records.PLAN_COMPUTE_GUESS_S`;
    after each batch, of the
    smoothed round trip (s), the median move time of the readings so far (s) and the last
    step's compute time (s), with :data:`~ground.records.PLAN_RIDE_OUT_S` of outage to read
    through (the first plan, made before any reading, covers the round trip alone: it goes
    out sooner).  The readings the edge walks ahead of those told, ``choose_depth`` of the
    same times less one, go to :meth:`~ground.mission.loop.Mission.set_edge_ahead` after each
    batch.  With ``edge_lag`` the plans go through the predicted stop
    (``MissionConfig.plan_past_stop``, as :func:`ground.mission.loop.run_mission`'s with an edge
    lag): the edge walking on never waits for the ground's confirmation of a stop.
    """
    if (config.plan_tail or config.plan_policy) and edge_lag is None:
        raise ValueError("mission: plan_tail and plan_policy need an edge lag (the mission "
                         "told readings as they come): told a walk once it leaves the plan, the "
                         "ground would wait for the readings below the tree too")
    if edge_lag is not None and not config.plan_past_stop:
        config = dataclasses.replace(config, plan_past_stop=True)  # the edge walks on
    # a real round trip first (the MissionStart answered by the edge's status): the depth and
    # the re-send timing of the plans depend on it
    source.wait_round_trip(PLAN_RTT_WAIT_S)
    mission = Mission(config, observers, prior_readings)
    moves: list[float] = []
    if config.plan_depth == PLAN_DEPTH_AUTO and source.srtt:  # the start's round trip
        # (the first plan goes out fast: shallow; the next ones read through outages too)
        mission.set_plan_depth(choose_depth(rtt_s=float(source.srtt), move_s=PLAN_MOVE_GUESS_S,
                                            compute_s=PLAN_COMPUTE_GUESS_S,
                                            max_depth=PLAN_MAX_DEPTH))
    while (tree := mission.plan()) is not None:
        batch = source.walk_plan(tree, tell_after=edge_lag)
        if not batch:  # every node of this tree was told: plan again from the readings
            continue
        moves += [float((m.extras or {}).get("move_time", 0.0)) for _, m in batch]
        step = mission.step
        compute = 0.0 if step is None else float(step.inference_s + step.inquiry_s)
        rtt = float(source.srtt or 0.0)
        move = sorted(moves)[len(moves) // 2]
        if config.plan_depth == PLAN_DEPTH_AUTO:
            mission.set_plan_depth(choose_depth(
                rtt_s=rtt, move_s=move, compute_s=compute,
                max_depth=PLAN_MAX_DEPTH, outage_s=PLAN_RIDE_OUT_S))
        # the readings the edge walks ahead of those told while the link holds: a plan the
        # full posterior disagrees with keeps that many levels (Mission.set_edge_ahead)
        mission.set_edge_ahead(choose_depth(rtt_s=rtt, move_s=move, compute_s=compute,
                                            max_depth=mission.plan_depth) - 1)
        # With an edge lag the mission is told ``edge_lag`` readings per step, however many
        # came at once (after an outage, a stall): it stops at the reading it would stop at
        # had they come one by one, as ``run_mission``'s emulator with that lag, and the
        # readings the edge took past that stop go unused.  A later chunk is told under the
        # plan version then current (``ii replay`` tells the same readings per step).
        size = len(batch) if edge_lag is None else edge_lag
        for k in range(0, len(batch), size):
            if k:  # the step of the readings told so far
                # no policy: the edge would choose many readings from a posterior that lacks
                # the rest of this batch, which the ground holds already (not sent, not made)
                mission.set_plan_policy(False)
                if (later := mission.plan()) is None:
                    break
                # the edge walks on with it meanwhile if it waits (its nodes below the
                # readings of this batch are new to it): after an outage it took them all
                if not config.plan_policy:
                    source.offer_plan(later)
            mission.tell_planned(batch[k:k + size], plan_version=tree.version if k == 0
                                 else None)
        mission.set_plan_policy(True)
    assert mission.result is not None
    return mission.result


def _os_error(exc: OSError) -> str:
    """One line for an OSError: the file, the problem and its errno name."""
    code = errno.errorcode.get(exc.errno or 0, "")
    where = f"{exc.filename}: " if exc.filename else ""
    return f"{where}{exc.strerror or exc}{f' ({code})' if code else ''}"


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


def run_ground(config: MissionConfig, outputs: OutputConfig,
               runtime: GroundRuntimeConfig) -> int:
    """Run the mission ``config`` on every instrument of ``runtime`` with readings from their
    edges over Zenoh, writing ``outputs``; close everything.  Call from the main thread (SIGTERM
    ends the missions).  Returns the exit code: 0 ok, 1 a mission or the session failed, 2 a
    bad option (Zenoh config, log to resume), 130 / 128 + signal when interrupted."""
    try:
        cfg = config_from_options(runtime.zenoh)
    except Exception as exc:  # ValueError, KeyExprError, zenoh errors from a config file
        print(f"{runtime.prog}: {zenoh_error_text(exc)}", file=sys.stderr)
        return 2
    fleet = runtime.fleet
    missions: list[_Mission] = []
    for name in runtime.instruments:
        mine = dataclasses.replace(
            outputs, log_path=per_instrument(outputs.log_path, name, fleet),
            summary=per_instrument(outputs.summary, name, fleet),
            plot_dir=per_instrument(outputs.plot_dir, name, fleet))
        mission_id = runtime.mission_id
        if fleet and runtime.mission_id:
            mission_id = f"{runtime.mission_id}-{name}"
        out: TextIO = _LinePrefixer(sys.stdout, f"[{name}] ") if fleet else sys.stdout
        err: TextIO = _LinePrefixer(sys.stderr, f"[{name}] ") if fleet else sys.stderr
        missions.append(_Mission(name, config, mine, runtime, mission_id, out, err))

    def on_term(signum: int, _frame: object) -> None:
        raise _Terminated(128 + signum)

    old = signal.signal(signal.SIGTERM, on_term)
    session = None
    code = 0
    try:
        try:
            session = zenoh.open(cfg)
        except Exception as exc:  # zenoh.ZError
            print(f"{runtime.prog}: cannot open the zenoh session: {zenoh_error_text(exc)}",
                  file=sys.stderr)
            return 1
        for m in missions:
            try:
                _prepare(m, session)
            except (OSError, ValueError) as exc:
                print(f"{runtime.prog}: {m.instrument}: {exc}", file=sys.stderr)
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
        if runtime.stats_path:
            stats = {m.instrument: _stats(m) for m in missions if m.source is not None}
            try:
                Path(runtime.stats_path).write_text(json.dumps(stats, indent=2) + "\n")
            except OSError as exc:
                print(f"{runtime.prog}: --stats: {_os_error(exc)}", file=sys.stderr)
                code = max(code, 1)
    except _Terminated as exc:
        print(f"{runtime.prog}: terminated", file=sys.stderr)
        code = int(exc.code or 143)
    except KeyboardInterrupt:
        print(f"{runtime.prog}: interrupted", file=sys.stderr)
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


__all__ = ["GroundRuntimeConfig", "MOTIONS", "per_instrument", "run_ground",
           "run_remote_planned"]
