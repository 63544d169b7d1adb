"""``ii log info|recover|export``, ``ii replay`` and ``ii report``: working with MCAP mission
logs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ground import records as R
from ground.cli.checks import UsageError, check_output_file
from ground.logs.info import info_dict
from ground.logs.missionlog import export_json, load_mission, reading_point, recover
from ground.logs.replay import replay
from ground.views.console import Progress
from ground.views.report import write_report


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
    ex = sub.add_parser(
        "export", help="a copy of a log whose msgpack channels are JSON with JSON Schemas",
        description="Copy SOURCE to TARGET (a new file) with every msgpack channel (/mission/*, "
                    "/protocol/*) as a json channel carrying its JSON Schema (encoding "
                    "jsonschema), so that `mcap cat --json`, Foxglove and @mcap/core readers "
                    "decode every channel; the other channels are copied as they are. A "
                    "message that is not JSON of its schema goes to /export/unconverted. "
                    "SOURCE is never changed; a truncated SOURCE gives its complete records.")
    ex.add_argument("source", type=Path, help="mission or edge protocol log (.mcap)")
    ex.add_argument("target", type=Path, help="the JSON copy (.mcap; must not exist)")
    ex.set_defaults(func=_export)

    rp = subparsers.add_parser(
        "replay", help="re-run inference on a log's readings and check its decisions",
        description="Re-run the logged mission on its readings with its seed; report every "
                    "divergence from the logged steps.  Exit code 1 on divergence.")
    rp.add_argument("file", type=Path, help="mission log (.mcap)")
    rp.add_argument("--rtol", type=float, default=0.0,
                    help="relative tolerance for non-decision numbers (default 0: bit-exact)")
    rp.add_argument("--quiet", action="store_true",
                    help="no progress (on stderr: one line per step when not a terminal)")
    rp.set_defaults(func=_replay)

    rr = subparsers.add_parser(
        "report", help="Figure 2 panels and the convergence plot from a log alone",
        description="Draw the mission's figures from the log (no simulator needed).")
    rr.add_argument("file", type=Path, help="mission log (.mcap)")
    rr.add_argument("--out", type=Path, required=True, help="directory for the figures")
    rr.add_argument("--quiet", action="store_true",
                    help="no progress (on stderr: one line per figure when not a terminal)")
    rr.add_argument("--combined", action="store_true",
                    help="also the six-panel figure2_combined.png (the paper's Figure 2)")
    rr.set_defaults(func=_report)


def _info(args: argparse.Namespace) -> int:
    try:
        d = info_dict(args.file)
    except (OSError, ValueError) as exc:
        print(f"ii log info: {exc}", file=sys.stderr)
        return 2
    if d["mission_id"] is None and d["config"]["model"] is None:
        print(f"ii log info: {args.file}: not a mission log ({d['bytes']} bytes, "
              f"{d['messages']} messages, no {R.TOPIC_CONFIG} record)", file=sys.stderr)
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
    for t in d["takeovers"]:
        print(f"takeover: at reading {t['at_reading']} by worker {t['worker']} "
              f"({d['replayed_steps']} step(s) replayed without their inquiry)")
    print("channels:")
    for topic, ch in d["channels"].items():
        print(f"  {topic:<48} {ch['encoding']:<9} {ch['schema'] or '-':<24} {ch['messages']:>6}")
    return 0


def _json_default(o: Any) -> Any:
    if isinstance(o, bytes):
        return o.hex()
    return str(o)


def _describe(prog: str, copy: Any, source: Path, target: Path) -> int:
    """Run ``copy(source, target)`` (recover, export) and print its report's line; exit code
    (2 and one line naming ``prog`` when it fails)."""
    try:
        rep = copy(source, target)
    except (OSError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    print(rep.describe())
    return 0


def _recover(args: argparse.Namespace) -> int:
    return _describe("ii log recover", recover, args.broken, args.fixed)


def _export(args: argparse.Namespace) -> int:
    try:  # before any work
        if not args.source.is_file():
            raise UsageError(f"SOURCE: {args.source}: no such file")
        check_output_file(args.target, "TARGET", may_exist=False)
    except UsageError as exc:
        print(f"ii log export: {exc}", file=sys.stderr)
        return 2
    return _describe("ii log export", export_json, args.source, args.target)


class _StepProgress:
    """Replay progress: one item per replayed step (``--quiet``: none)."""

    def __init__(self, total: int) -> None:
        self.progress = Progress("replay", total, unit="step")

    def on_step(self, step: Any) -> None:
        self.progress.item(f"({step.n} readings)")

    def on_progress(self, n: int, text: str) -> None:
        if not self.progress.tty:
            print(f"replay: [{n:3d} readings] {text} ...", file=self.progress.stream)


def _replay(args: argparse.Namespace) -> int:
    try:
        steps = len(load_mission(args.file).steps)
    except (OSError, ValueError) as exc:
        print(f"ii replay: {exc}", file=sys.stderr)
        return 2
    shown = [] if args.quiet else [_StepProgress(steps)]
    try:
        rep = replay(args.file, rtol=args.rtol, observers=shown)
    except (OSError, ValueError) as exc:
        print(f"ii replay: {exc}", file=sys.stderr)
        return 2
    finally:
        for p in shown:
            p.progress.close()
    print(rep.describe())
    return 0 if rep.ok else 1


def _report(args: argparse.Namespace) -> int:
    progress = None if args.quiet else Progress("report", unit="figure")

    def drawn(_i: int, total: int, path: Path) -> None:
        assert progress is not None
        progress.total = total
        progress.item(path.name)

    try:
        files = write_report(args.file, args.out, progress=None if progress is None else drawn,
                             combined=args.combined)
    except (OSError, ValueError) as exc:
        print(f"ii report: {exc}", file=sys.stderr)
        return 2
    finally:
        if progress is not None:
            progress.close()
    for f in files:
        print(f)
    return 0
