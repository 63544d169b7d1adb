"""``ii link``: run your own processes over an emulated bad link (network namespaces, needs root).

Two ways to use it:

- one shot: ``ii link run --delay 250ms --loss 0.1 -- GROUND-CMD ::: EDGE-CMD`` makes the link,
  runs the first command in host ``ground`` and the second in host ``edge``, stops both when one
  exits (``--wait all``: when both have), prints the link counters and removes the link;
- by hand: ``ii link up --name demo --delay 1s`` makes a link that stays, then
  ``ii link exec demo ground -- CMD``, ``ii link cut demo --for 10s``, ``ii link set demo
  --loss 0.2``, ``ii link status``, and ``ii link down demo``.

In commands, ``{ground}`` / ``{edge}`` (the host names) are replaced by the hosts' addresses and
``II_LINK_ADDR_GROUND`` / ``II_LINK_ADDR_EDGE`` are set in their environment.  Times take units
(``250ms``, ``1.5s``, ``2min``; a bare number is seconds); loss is a fraction (0.1 = 10 %); rates
take ``kbit``/``mbit`` (bits/s) or ``kB``/``MB``/``KiB`` (bytes/s; a bare number is bytes/s).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from typing import Any

_DURATION_UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "sec": 1.0, "min": 60.0, "h": 3600.0}
_NUM = r"([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)"


def parse_duration(text: str) -> float:
    """Seconds in ``text``: ``"250ms"``, ``"1.5s"``, ``"2min"``, ``"0.25"`` (bare = seconds)."""
    m = re.fullmatch(_NUM + r"\s*([a-z]*)", str(text).strip().lower())
    if not m or (m.group(2) and m.group(2) not in _DURATION_UNITS):
        raise argparse.ArgumentTypeError(
            f"not a duration: {text!r} (use e.g. 250ms, 1.5s, 2min; a bare number is seconds)"
        )
    return float(m.group(1)) * _DURATION_UNITS.get(m.group(2) or "s", 1.0)


def parse_rate(text: str) -> float:
    """Bytes per second in ``text``: ``"1mbit"``/``"512kbit"`` (bits/s), ``"100kB"``, ``"1MB"``,
    ``"64KiB"`` (bytes/s, optional ``/s``), ``"125000"`` (bare = bytes/s)."""
    t = str(text).strip().replace("/s", "").replace("ps", "")
    m = re.fullmatch(_NUM + r"\s*([kKmMgG]?)(i?)(bit|b|B|)", t)
    if not m or float(m.group(1)) <= 0:
        raise argparse.ArgumentTypeError(
            f"not a rate: {text!r} (use e.g. 1mbit, 512kbit, 100kB, 1MB, or bytes/s)"
        )
    value, prefix, binary, unit = m.groups()
    base = 1024.0 if binary else 1000.0
    scale = base ** {"": 0, "k": 1, "m": 2, "g": 3}[prefix.lower()]
    rate = float(value) * scale
    return rate / 8 if unit in ("bit", "b") else rate


def parse_size(text: str) -> int:
    """Bytes in ``text``: ``"64kB"``, ``"1MB"``, ``"64KiB"``, ``"65536"``."""
    try:
        n = parse_rate(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"not a size: {text!r} (use e.g. 64kB, 1MB, 64KiB or bytes)"
        ) from None
    return max(1, int(round(n)))


def parse_fraction(text: str) -> float:
    """A loss fraction in [0, 1): ``"0.1"`` or ``"10%"``."""
    t = str(text).strip()
    try:
        v = float(t[:-1]) / 100 if t.endswith("%") else float(t)
    except ValueError:
        v = -1.0
    if not 0 <= v < 1:
        raise argparse.ArgumentTypeError(f"loss must be a fraction in [0, 1), got {text!r}")
    return v


def parse_outage(text: str) -> tuple[float, float]:
    """``START:DURATION`` (each a duration) -> (start_s, duration_s)."""
    parts = str(text).split(":")
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(
            f"outage must be START:DURATION (e.g. 5s:10s), got {text!r}"
        )
    start, dur = parse_duration(parts[0]), parse_duration(parts[1])
    if dur <= 0:
        raise argparse.ArgumentTypeError(f"outage duration must be > 0, got {text!r}")
    return (start, dur)


# --------------------------------------------------------------------------- parsers

_FIELDS = (  # (option, LinkProfile field, type, help)
    ("delay", "delay_s", parse_duration, "one-way delay (e.g. 250ms)"),
    ("jitter", "jitter_s", parse_duration, "standard deviation of the delay (e.g. 20ms)"),
    ("loss", "loss", parse_fraction, "random frame loss as a fraction (0.1 = 10%%)"),
    ("rate", "rate_bytes_s", parse_rate, "bottleneck rate (e.g. 1mbit, 100kB; bare = bytes/s)"),
    ("queue", "queue_bytes", parse_size, "bottleneck queue (default: 0.5 s of the rate)"),
)


def _add_profile_options(p: argparse.ArgumentParser, for_set: bool = False) -> None:
    g = p.add_argument_group(
        "link profile (hosts[0] -> hosts[1]; the reverse is the same unless --reverse-* is given)"
    )
    for opt, _field, typ, hlp in _FIELDS:
        g.add_argument(f"--{opt}", type=typ, default=None, help=hlp)
    if not for_set:
        for opt, _field, typ, _hlp in _FIELDS:
            g.add_argument(f"--reverse-{opt}", type=typ, default=None,
                           help=f"--{opt} of hosts[1] -> hosts[0] only")
        g.add_argument("--outage", type=parse_outage, action="append", default=[],
                       metavar="START:DUR",
                       help="scheduled outage of both directions, after the link is up "
                            "(e.g. 5s:10s); repeatable")
        g.add_argument("--reorder", action="store_true",
                       help="let jitter reorder frames (default: keep order)")
        g.add_argument("--seed", type=int, default=0, help="seed of loss and jitter")


def _add_net_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hosts", default="ground,edge",
                   help="names of the two hosts, comma separated (default ground,edge)")
    p.add_argument("--subnet", default="10.77.0.0/24",
                   help="private network of the hosts (default 10.77.0.0/24: .1 and .2)")
    p.add_argument("--mtu", type=int, default=1500, help="MTU, bytes")
    p.add_argument("--static-neighbors", action="store_true",
                   help="permanent ARP entries (no ARP across the link)")
    p.add_argument("--congestion", default=None, metavar="NAME",
                   help="TCP congestion control of both hosts' route over the link (ip route "
                        "... congctl NAME, e.g. cubic; default: the kernel's)")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``ii link`` and its subcommands."""
    p = subparsers.add_parser(
        "link", help="emulate a bad network link between two namespaces (root)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
    sub = p.add_subparsers(dest="link_command", metavar="ACTION")

    run = sub.add_parser(
        "run", help="make a link, run GROUND-CMD ::: EDGE-CMD on it, remove it",
        description="Make a link, run the first command in hosts[0] and the second in hosts[1] "
        "(separated by ':::'), stop the other when one exits, print the counters, remove the "
        "link. Example: ii link run --delay 250ms --loss 0.1 -- ii router --listen "
        "tcp/{ground}:7447 ::: ii edge --connect tcp/{ground}:7447",
    )  # fmt: skip
    _add_profile_options(run)
    _add_net_options(run)
    run.add_argument("--wait", choices=("any", "all"), default="any",
                     help="stop when any command exits (default) or wait for all")
    run.add_argument("commands", nargs=argparse.REMAINDER, metavar="-- CMD ::: CMD",
                     help="command for hosts[0], then ':::', then command for hosts[1]")
    run.set_defaults(func=_cmd_run)

    up = sub.add_parser("up", help="make a link that stays until `ii link down`")
    up.add_argument("--name", default=None, help="instance name ([a-z0-9_]); default random")
    _add_profile_options(up)
    _add_net_options(up)
    up.set_defaults(func=_cmd_up)

    down = sub.add_parser("down", help="remove links (kills every process inside)")
    down.add_argument("names", nargs="*", help="instances to remove")
    down.add_argument("--all", action="store_true",
                      help="remove every detached or stale link (not those owned by a running "
                           "process such as a test, unless --force)")
    down.add_argument("--force", action="store_true", help="with --all: remove owned links too")
    down.set_defaults(func=_cmd_down)

    st = sub.add_parser("status", help="list links with addresses, profile and counters")
    st.add_argument("names", nargs="*", help="instances (default all)")
    st.add_argument("--json", action="store_true", help="machine-readable output")
    st.set_defaults(func=_cmd_status)

    ex = sub.add_parser("exec", help="run a command inside a host of a link")
    ex.add_argument("name")
    ex.add_argument("host")
    ex.add_argument("command", nargs=argparse.REMAINDER, metavar="-- CMD")
    ex.set_defaults(func=_cmd_exec)

    cut = sub.add_parser("cut", help="cut a link now (until `restore`, or --for a while)")
    cut.add_argument("name")
    cut.add_argument("--for", dest="seconds", type=parse_duration, default=None,
                     help="restore after this long (e.g. 10s)")
    cut.add_argument("--direction", default=None, help="e.g. ground->edge (default both)")
    cut.set_defaults(func=_cmd_cut)

    rs = sub.add_parser("restore", help="undo `cut`")
    rs.add_argument("name")
    rs.add_argument("--direction", default=None, help="e.g. ground->edge (default both)")
    rs.set_defaults(func=_cmd_restore)

    se = sub.add_parser("set", help="change the profile of a running link")
    se.add_argument("name")
    se.add_argument("--direction", default=None, help="e.g. ground->edge (default both)")
    _add_profile_options(se, for_set=True)
    se.set_defaults(func=_cmd_set)


# --------------------------------------------------------------------------- helpers


def _profiles(a: argparse.Namespace) -> tuple[Any, Any]:
    from sim.link.emulator import LinkProfile

    fwd = {f: getattr(a, o) for o, f, _t, _h in _FIELDS if getattr(a, o) is not None}
    fwd["outages"] = tuple(a.outage)
    fwd["reorder"] = a.reorder
    rev = dict(fwd)
    rev.update({f: getattr(a, f"reverse_{o}") for o, f, _t, _h in _FIELDS
                if getattr(a, f"reverse_{o}") is not None})
    return LinkProfile.from_dict(fwd), LinkProfile.from_dict(rev)


def _link_kwargs(a: argparse.Namespace) -> dict[str, Any]:
    fwd, rev = _profiles(a)
    return {
        "profile": fwd, "reverse": rev, "hosts": [h.strip() for h in a.hosts.split(",")],
        "subnet": a.subnet, "mtu": a.mtu, "seed": a.seed, "static_neighbors": a.static_neighbors,
        "congestion": a.congestion,
    }  # fmt: skip


def _need_root() -> int | None:
    if os.geteuid() != 0:
        print("ii link: needs root (network namespaces and veth pairs)", file=sys.stderr)
        return 1
    return None


def _state_or_fail(name: str) -> dict[str, Any]:
    from sim.link.emulator import read_state

    state = read_state(name)
    if state is None:
        raise SystemExit(f"ii link: no link named {name!r} (see `ii link status`)")
    return state


def _substitute(argv: list[str], addresses: dict[str, str]) -> list[str]:
    out = []
    for arg in argv:
        for h, ad in addresses.items():
            arg = arg.replace("{" + h + "}", ad)
        out.append(arg)
    return out


def _env(addresses: dict[str, str]) -> dict[str, str]:
    env = dict(os.environ)
    for h, ad in addresses.items():
        env[f"II_LINK_ADDR_{h.upper()}"] = ad
    return env


def _describe(profile: dict[str, Any]) -> str:
    """``delay_s=0.25, loss=0.1`` for the fields that differ from an ideal link, or ``ideal``."""
    parts = [f"{k}={v}" for k, v in profile.items() if v not in (None, [], 0, 0.0, False)]
    return ", ".join(parts) or "ideal"


def _print_info(link_state: dict[str, Any], stats: dict[str, Any] | None) -> None:
    name = link_state["name"]
    print(f"link {name}")
    for h in link_state["hosts"]:
        ns = link_state["namespaces"][h]
        print(f"  {h:<8} {link_state['addresses'][h]:<15} netns {ns}  "
              f"(ii link exec {name} {h} -- CMD)")
    for d, prof in link_state["directions"].items():
        if stats and d in stats:
            s = stats[d]
            print(f"  {d}: {_describe(s['profile'])}")
            print(f"      frames in {s['rx_frames']} out {s['tx_frames']} lost {s['lost']} "
                  f"outage {s['outage_drops']} queue {s['queue_drops']} "
                  f"in-flight {s['in_flight']}{'  DOWN' if s['down'] else ''}")
        else:
            print(f"  {d}: {_describe(prof)}")


# --------------------------------------------------------------------------- subcommands


def _cmd_up(a: argparse.Namespace) -> int:
    if (rc := _need_root()) is not None:
        return rc
    from sim.link.emulator import LinkEmulator, control, read_state

    try:
        link = LinkEmulator(name=a.name, detached=True, **_link_kwargs(a)).start()
    except ValueError as exc:
        print(f"ii link up: {exc}", file=sys.stderr)
        return 2
    state = read_state(link.name) or {}
    _print_info(state, control(link.state_dir, {"op": "stats"})["directions"])
    print(f"remove with: ii link down {link.name}")
    return 0


def _cmd_down(a: argparse.Namespace) -> int:
    if (rc := _need_root()) is not None:
        return rc
    from sim.link import netns
    from sim.link.emulator import list_instances, read_state, teardown_instance

    names = list(a.names)
    if a.all:
        for n in list_instances():
            st = read_state(n)
            owned = bool(st and netns.is_alive(st.get("owner_pid"), st.get("owner_start")))
            if not owned or a.force:
                names.append(n)
            else:
                print(f"ii link down: leaving {n} (owned by running pid {st['owner_pid']}; "
                      "--force removes it)", file=sys.stderr)
    elif not names:
        print("ii link down: give link names or --all", file=sys.stderr)
        return 2
    rc = 0
    known = set(list_instances())
    for n in dict.fromkeys(names):
        if n not in known:
            print(f"ii link down: no link named {n!r}", file=sys.stderr)
            rc = 1
            continue
        problems = teardown_instance(n)
        if problems:
            print(f"ii link down {n}: {'; '.join(problems)}", file=sys.stderr)
            rc = 1
        else:
            print(f"removed link {n}")
    return rc


def _cmd_status(a: argparse.Namespace) -> int:
    from sim.link import netns
    from sim.link.emulator import (
        control,
        instance_dir,
        instance_namespaces,
        list_instances,
        read_state,
    )

    names = a.names or list_instances()
    report = {}
    for n in names:
        st = read_state(n)
        entry: dict[str, Any] = {"name": n, "state": st, "namespaces": instance_namespaces(n)}
        try:
            entry["stats"] = control(instance_dir(n), {"op": "stats"}, timeout_s=2.0)
        except (OSError, ValueError):
            entry["stats"] = None
        entry["owner_alive"] = bool(st and netns.is_alive(st.get("owner_pid"),
                                                          st.get("owner_start")))
        report[n] = entry
    if a.json:
        print(json.dumps(report, indent=1))
        return 0
    if not report:
        print("no links")
    for n, e in report.items():
        if e["state"] is None:
            print(f"link {n}: namespaces {e['namespaces']} without state (stale; "
                  f"`ii link down {n}`)")
            continue
        _print_info(e["state"], e["stats"]["directions"] if e["stats"] else None)
        s = e["state"]
        who = ("detached" if s.get("detached") else
               f"owned by pid {s.get('owner_pid')}" + ("" if e["owner_alive"] else " (gone)"))
        up = f"up {e['stats']['uptime_s']:.1f} s" if e["stats"] else "forwarder NOT running"
        print(f"  {who}, {up}")
    return 0


def _cmd_exec(a: argparse.Namespace) -> int:
    if (rc := _need_root()) is not None:
        return rc
    st = _state_or_fail(a.name)
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if a.host not in st["hosts"]:
        print(f"ii link exec: host must be one of {', '.join(st['hosts'])}", file=sys.stderr)
        return 2
    if not cmd:
        print("ii link exec: give a command after --", file=sys.stderr)
        return 2
    cmd = _substitute(cmd, st["addresses"])
    os.execvpe("ip", ["ip", "netns", "exec", st["namespaces"][a.host], *cmd],
               _env(st["addresses"]))
    return 127  # not reached


def _directions(st: dict[str, Any], direction: str | None) -> list[str] | None:
    if direction is None:
        return None
    if direction not in st["directions"]:
        raise SystemExit(f"ii link: direction must be one of {', '.join(st['directions'])}")
    return [direction]


def _cmd_cut(a: argparse.Namespace) -> int:
    from sim.link.emulator import control, instance_dir

    st = _state_or_fail(a.name)
    dirs = _directions(st, a.direction)
    if a.seconds is not None:
        control(instance_dir(a.name), {"op": "outage", "seconds": a.seconds, "directions": dirs})
        print(f"link {a.name} cut for {a.seconds:g} s")
    else:
        control(instance_dir(a.name), {"op": "cut", "directions": dirs})
        print(f"link {a.name} cut (ii link restore {a.name})")
    return 0


def _cmd_restore(a: argparse.Namespace) -> int:
    from sim.link.emulator import control, instance_dir

    st = _state_or_fail(a.name)
    control(instance_dir(a.name), {"op": "restore", "directions": _directions(st, a.direction)})
    print(f"link {a.name} restored")
    return 0


def _cmd_set(a: argparse.Namespace) -> int:
    from sim.link.emulator import LinkProfile, control, instance_dir

    st = _state_or_fail(a.name)
    changes = {f: getattr(a, o) for o, f, _t, _h in _FIELDS if getattr(a, o) is not None}
    if not changes:
        print("ii link set: nothing to change (give --delay, --loss, ...)", file=sys.stderr)
        return 2
    LinkProfile.from_dict(changes)
    control(instance_dir(a.name), {"op": "set", "profile": changes,
                                   "directions": _directions(st, a.direction)})
    print(f"link {a.name}: set {changes}")
    return 0


def _split_commands(words: list[str]) -> list[list[str]]:
    if words[:1] == ["--"]:
        words = words[1:]
    cmds: list[list[str]] = [[]]
    for w in words:
        if w == ":::":
            cmds.append([])
        else:
            cmds[-1].append(w)
    return cmds


def _cmd_run(a: argparse.Namespace) -> int:
    if (rc := _need_root()) is not None:
        return rc
    from sim.link.emulator import LinkEmulator

    cmds = _split_commands(a.commands)
    if len(cmds) > 2 or not all(cmds):
        print("ii link run: give `-- CMD` or `-- CMD ::: CMD` (one per host)", file=sys.stderr)
        return 2
    try:
        link = LinkEmulator(**_link_kwargs(a))
    except ValueError as exc:
        print(f"ii link run: {exc}", file=sys.stderr)
        return 2

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    rc = 0
    try:
        with link:
            print(f"[ii link] link {link.name} up: " + ", ".join(
                f"{h} {link.addr(h)} (netns {link.netns(h)})" for h in link.hosts
            ), file=sys.stderr)
            env = _env(link.addresses)
            procs = []
            for host, cmd in zip(link.hosts, cmds, strict=False):
                argv = _substitute(cmd, link.addresses)
                print(f"[ii link] {host} ({link.addr(host)}): {' '.join(argv)}", file=sys.stderr)
                procs.append(link.popen(host, argv, env=env, start_new_session=False))
            t0 = time.monotonic()
            try:
                while True:
                    codes = [p.poll() for p in procs]
                    if (a.wait == "any" and any(c is not None for c in codes)) or all(
                        c is not None for c in codes
                    ):
                        break
                    time.sleep(0.05)
                rc = next((c for c in codes if c), 0) or 0
            except KeyboardInterrupt:
                rc = 130
            for p in procs:
                if p.poll() is None:
                    p.terminate()
            for p in procs:
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
            stats = link.stats()
            print(f"[ii link] ran {time.monotonic() - t0:.1f} s", file=sys.stderr)
            for d, s in stats.items():
                print(f"[ii link] {d}: frames in {s.rx_frames} out {s.tx_frames} lost {s.lost} "
                      f"outage {s.outage_drops} queue {s.queue_drops}", file=sys.stderr)
    except KeyboardInterrupt:
        rc = 130
    finally:
        signal.signal(signal.SIGTERM, old)
    return rc
