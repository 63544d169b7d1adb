"""``ii log info|recover``, ``ii replay`` and ``ii report``: working with MCAP mission logs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``log`` (with ``info`` and ``recover``), ``replay`` and ``report``."""
    p = subparsers.add_parser("log", help="inspect or repair an MCAP mission log")
    sub = p.add_subparsers(dest="log_command", metavar="ACTION", required=True)
    info = sub.add_parser("info", help="mission, readings, result and channels of a log",
                          description="Print what a mission log holds (complete or truncated).")
    info.add_argument("file", type=Path, help="mission log (.mcap)")
    info.add_argument("--json", action="store_true", help="print plain JSON instead of text")
    info.set_defaults(func=_info)
    rec = sub.add_parser(
        "recover", help="rewrite a crashed (truncated) log into a complete MCAP file",
        description="Copy every complete record of BROKEN into FIXED and write the summary, "
                    "indexes and footer.  FIXED may be the same path as BROKEN.")
    rec.add_argument("broken", type=Path)
    rec.add_argument("fixed", type=Path)
    rec.set_defaults(func=_recover)

    rp = subparsers.add_parser(
        "replay", help="re-run inference on a log's readings and check its decisions",
        description="Re-run the logged mission on its readings with its seed; report every "
                    "divergence from the logged steps.  Exit code 1 on divergence.")
    rp.add_argument("file", type=Path, help="mission log (.mcap)")
    rp.add_argument("--rtol", type=float, default=0.0,
                    help="relative tolerance for non-decision numbers (default 0: bit-exact)")
    rp.set_defaults(func=_replay)

    rr = subparsers.add_parser(
        "report", help="Figure 2 panels and the convergence plot from a log alone",
        description="Draw the mission's figures from the log (no simulator needed).")
    rr.add_argument("file", type=Path, help="mission log (.mcap)")
    rr.add_argument("--out", type=Path, required=True, help="directory for the figures")
    rr.set_defaults(func=_report)


def info_dict(path: Path) -> dict[str, Any]:
    """Plain summary of a log (what ``ii log info --json`` prints)."""
    from ground.logs.missionlog import load_mission

    log = load_mission(path)
    cfg = log.config or {}
    protocol: dict[str, int] = {}
    for p in log.protocol:
        protocol[p["topic"]] = protocol.get(p["topic"], 0) + 1
    result = log.result
    res_summary = None
    if result is not None:
        res_summary = {k: result.get(k) for k in ("converged", "stop_reason", "n_measurements",
                                                   "estimate", "models")}
    return {
        "file": str(path),
        "complete": log.complete,
        "truncated_at": log.error,
        "bytes": log.bytes_total,
        "mission_id": log.mission_id,
        "started_utc": log.started_utc,
        "software": log.software,
        "config": {k: cfg.get(k) for k in ("model", "seed", "max_measurements", "tolerance_cm",
                                           "n_live", "compare_models", "reachable")},
        "scene": log.scene,
        "readings": len(log.readings),
        "steps": len(log.steps),
        "last_reading": log.readings[-1] if log.readings else None,
        "result": res_summary,
        "events": [e.get("kind") for e in log.events],
        "protocol_messages": protocol,
        "messages": log.n_messages,
        "channels": {t: {"encoding": e, "schema": s, "messages": n}
                     for t, (e, s, n) in sorted(log.channels.items())},
    }


def _info(args: argparse.Namespace) -> int:
    try:
        d = info_dict(args.file)
    except (OSError, ValueError) as exc:
        print(f"ii log info: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(d, indent=2, default=_json_default))
        return 0
    state = "complete"
    if not d["complete"]:
        state = f"TRUNCATED ({d['truncated_at']}) - see `ii log recover`"
    print(f"{d['file']}: {state}, {d['bytes']} bytes, {d['messages']} messages")
    print(f"mission {d['mission_id']}  started {d['started_utc']}")
    sw = d["software"]
    print(f"software: intelligent-instrument {sw.get('intelligent-instrument', '?')}"
          f"{' @ ' + sw['git_commit'][:12] if sw.get('git_commit') else ''}, "
          f"python {sw.get('python', '?')}, numpy {sw.get('numpy', '?')}")
    c = d["config"]
    print(f"config: model {c['model']}, seed {c['seed']}, max {c['max_measurements']} readings, "
          f"tolerance {c['tolerance_cm']} cm, n_live {c['n_live']}, workspace {c['reachable']}")
    if d["scene"]:
        print(f"scene: {d['scene'].get('shape')} {d['scene'].get('params')}")
    print(f"readings: {d['readings']}  steps: {d['steps']}")
    r = d["last_reading"]
    if r:
        from ground.logs.missionlog import reading_point

        x, y = reading_point(r)
        print(f"  last reading n={r.get('n')}: value {r.get('value'):.4g} at "
              f"({x:.3f}, {y:.3f}) cm")
    res = d["result"]
    if res:
        print(f"result: converged {res['converged']} ({res['stop_reason']}) after "
              f"{res['n_measurements']} readings")
        est = res.get("estimate") or {}
        for name, p in (est.get("params") or {}).items():
            print(f"  {name} = {p['mean']:.3f} +- {p['sd']:.3f} {p.get('unit', '')}")
        for name, m in (res.get("models") or {}).items():
            print(f"  log Z[{name}] = {m['log_evidence']:.3f} +- {m['log_evidence_err']:.3f}")
    else:
        print("result: none (mission did not finish)")
    if d["events"]:
        print(f"events: {', '.join(str(e) for e in d['events'])}")
    print("channels:")
    for topic, ch in d["channels"].items():
        print(f"  {topic:<48} {ch['encoding']:<9} {ch['schema'] or '-':<24} {ch['messages']:>6}")
    return 0


def _json_default(o: Any) -> Any:
    if isinstance(o, bytes):
        return o.hex()
    return str(o)


def _recover(args: argparse.Namespace) -> int:
    from ground.logs.missionlog import recover

    try:
        rep = recover(args.broken, args.fixed)
    except (OSError, ValueError) as exc:
        print(f"ii log recover: {exc}", file=sys.stderr)
        return 2
    print(rep.describe())
    return 0


def _replay(args: argparse.Namespace) -> int:
    from ground.logs.replay import replay

    try:
        rep = replay(args.file, rtol=args.rtol)
    except (OSError, ValueError) as exc:
        print(f"ii replay: {exc}", file=sys.stderr)
        return 2
    print(rep.describe())
    return 0 if rep.ok else 1


def _report(args: argparse.Namespace) -> int:
    from ground.views.report import write_report

    try:
        files = write_report(args.file, args.out)
    except (OSError, ValueError) as exc:
        print(f"ii report: {exc}", file=sys.stderr)
        return 2
    for f in files:
        print(f)
    return 0


# --------------------------------------------------------------------------- ii mission hooks


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """``--log``, ``--no-log``, ``--foxglove`` and friends, for ``ii mission`` / ``ii ground``."""
    g = p.add_argument_group("mission log and live view")
    g.add_argument("--log", metavar="PATH.mcap", type=Path, default=None,
                   help="write the MCAP mission log here (default: a new file under "
                        "--log-dir named by UTC time and mission id)")
    g.add_argument("--log-dir", metavar="DIR", type=Path, default=Path("missions"),
                   help="directory of the default log file (default: missions)")
    g.add_argument("--no-log", action="store_true", help="do not write a mission log")
    g.add_argument("--foxglove", action="store_true",
                   help="serve the display channels live to Foxglove over WebSocket "
                        "(ws://HOST:PORT)")
    g.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST",
                   help="address of the live view server (default 127.0.0.1: this host only)")
    g.add_argument("--foxglove-port", type=int, default=8765, metavar="PORT",
                   help="port of the live view server (default 8765; 0 picks a free one)")
    g.add_argument("--foxglove-wait", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to this long for a viewer to subscribe before starting")


class MissionOutputs:
    """The log writer and live view of one mission, made from the ``add_log_arguments`` options.

    ``config``: the mission config with a mission id (one is made if it had none);
    ``observers``: put them first in the mission's observer list (the log fsyncs each reading
    before later observers run); :meth:`close` after the mission prints the log's path.
    ``writer``: an already open log (a resumed one) to use instead of opening a new file.
    """

    def __init__(self, args: argparse.Namespace, config: Any, scene: Any = None,
                 context: dict[str, Any] | None = None, writer: Any = None) -> None:
        import dataclasses

        from ground.logs.missionlog import MissionLogWriter, default_log_path, new_mission_id
        from ground.views.display import FoxgloveChannels

        if getattr(config, "mission_id", None) is None:
            config = dataclasses.replace(config, mission_id=new_mission_id())
        self.config = config
        self.observers: list[Any] = []
        self.writer: MissionLogWriter | None = None
        self.live: Any = None
        scene_d = scene.describe() if hasattr(scene, "describe") else scene
        if writer is not None:  # e.g. MissionLogWriter.resume(...) of a restarted ground
            writer.close_on_finish = False  # close() does it, after the runtime's last message
            self.writer = writer
            self.observers.append(writer)
        elif not getattr(args, "no_log", False):
            path = getattr(args, "log", None) or default_log_path(
                config.mission_id, getattr(args, "log_dir", None) or "missions")
            self.writer = MissionLogWriter(path, scene=scene_d, context=context,
                                           close_on_finish=False, channels=[FoxgloveChannels()])
            self.observers.append(self.writer)
        if getattr(args, "foxglove", False):
            from ground.views.live import LiveDisplay

            self.live = LiveDisplay(args.foxglove_host, args.foxglove_port,
                                    wait_for_subscriber=args.foxglove_wait, scene=scene_d)
            print(f"live view: open Foxglove, connect to {self.live.url}", file=sys.stderr)
            self.observers.append(self.live)

    def close(self) -> None:
        """Finish the log (if the mission did not) and stop the live view; print the path."""
        if self.live is not None:
            self.live.close()
        if self.writer is not None:
            self.writer.close()
            print(f"mission log: {self.writer.path}")
