"""Checks of a command line made before any work is done: every option's value, every output
path, the live view's port and the scene against the prior.

A mission's results must not be lost to a typo found after it has run, so ``ii mission`` and
``ii ground`` call these before the first reading.  Each check raises :class:`UsageError`, a
``ValueError`` whose message is one line that names the option (the caller prints it prefixed
with the command's name and exits with 2).  Nothing is left behind: a directory that does not
exist yet is not created, and the writability probe (a temporary file) is removed at once.
Lengths in cm, angles in degrees, times in seconds.
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from ground.mission.config import MissionConfig
from ground.records import PLAN_MAX_POLICY, PLAN_MAX_TAIL
from ground.science.models import Field, make_model
from ground.views.outputs import OutputConfig
from protocol.messages import ID_PATTERN
from protocol.session import MAX_SESSIONS


class UsageError(ValueError):
    """A bad option value or output path; the message is one line naming the option."""


def option_name(dest: str) -> str:
    """``--max-measurements`` for the argparse destination ``max_measurements``."""
    return "--" + dest.replace("_", "-")


Rule = tuple[str, Callable[[float], bool], str]
"""(argparse destination, test of the value, what the value must be)."""

MISSION_RULES: tuple[Rule, ...] = (
    ("seed", lambda v: v >= 0, ">= 0"),
    ("noise", lambda v: v > 0, "> 0 (reading units)"),
    ("tolerance", lambda v: v > 0, "> 0 cm"),
    ("max_measurements", lambda v: v >= 0, ">= 0"),
    ("n_live", lambda v: v >= 10, ">= 10"),
    ("confirm_n_live", lambda v: v == 0 or v >= 10, "0 or >= 10"),
    ("confirm_margin", lambda v: v >= 1, ">= 1"),
    ("decide_models", lambda v: v >= 0, ">= 0 nats"),
    ("spacing", lambda v: v > 0, "> 0 cm"),
    ("search_spacing", lambda v: v >= 0, ">= 0 cm"),
    ("foxglove_port", lambda v: 0 <= v <= 65535, "a TCP port, 0 .. 65535"),
    ("foxglove_wait", lambda v: v >= 0, ">= 0 s"),
    ("foxglove_linger", lambda v: v >= 0, ">= 0 s"),
    ("plan_tail", lambda v: 0 <= v <= PLAN_MAX_TAIL, f"0 to {PLAN_MAX_TAIL} readings"),
    ("plan_policy", lambda v: 0 <= v <= PLAN_MAX_POLICY, f"0 to {PLAN_MAX_POLICY} readings"),
)
"""The numeric options of ``ii mission`` (and ``ii ground``)."""

GROUND_RULES: tuple[Rule, ...] = (
    ("retry", lambda v: v > 0, "> 0 s"),
    ("reading_timeout", lambda v: v > 0, "> 0 s"),
    ("edge_wait", lambda v: v >= 0, ">= 0 s"),
    ("edge_sessions", lambda v: 1 <= v <= MAX_SESSIONS, f"within [1, {MAX_SESSIONS}]"),
)
"""The numeric options of ``ii ground``'s runtime."""


def check_plan_tail(args: argparse.Namespace) -> None:
    """``ii ground --plan-tail N`` and ``--plan-policy N`` need ``--edge-lag``: a ground told
    a plan's walk only once it leaves the plan would wait for the readings below the tree too
    (:class:`UsageError`); and the two exclude each other."""
    for dest, what in (("plan_tail", "--plan-tail"), ("plan_policy", "--plan-policy")):
        if getattr(args, dest, 0) and getattr(args, "edge_lag", None) is None:
            raise UsageError(f"{what} needs --edge-lag N (the mission told readings as they "
                             "come): without it the ground would wait for the readings below "
                             "the tree too")
    if getattr(args, "plan_tail", 0) and getattr(args, "plan_policy", 0):
        raise UsageError("--plan-tail and --plan-policy both read below a plan's tree; give "
                         "one of them")


def check_rules(args: argparse.Namespace, rules: Sequence[Rule]) -> None:
    """Check every numeric option of ``rules`` that ``args`` has (finite, and as the rule
    says); :class:`UsageError` naming the first bad one."""
    for dest, ok, what in rules:
        value = getattr(args, dest, None)
        if value is None:
            continue
        if not (math.isfinite(value) and ok(value)):
            raise UsageError(f"{option_name(dest)} must be {what}, got {value:g}")


def check_mission_id(mission_id: str | None) -> None:
    """``--mission-id``: the protocol's id pattern (it goes into every request id)."""
    if mission_id is not None and not ID_PATTERN.fullmatch(mission_id):
        raise UsageError(f"--mission-id: {mission_id[:40]!r} is not an id of letters, digits, "
                         f"'.', '_' or '-' ({ID_PATTERN.pattern})")


# --------------------------------------------------------------------------- the scene


def check_scene(kind: str, values: Sequence[float], fld: Field | None = None,
                prior: Mapping[str, tuple[float, float]] | None = None
                ) -> tuple[list[float], list[str]]:
    """Check a ``--scene`` against its shape's prior (the ranges a mission can find it in):
    the paper's, with the ranges of ``prior`` (``--prior``, ``{name: (lo, hi)}``, model units)
    that the shape has.

    A value outside a non-periodic parameter's prior range is refused (:class:`UsageError`:
    the mission would search the prior for 200 readings and report a shape that is not
    there); a periodic one (a square's angle, period 90 degrees) is taken modulo its period.
    Returns the values to use and the warnings to print (one line each)."""
    shape = make_model(kind, field=fld or Field(), prior=prior)
    out = [float(v) for v in values]
    warnings: list[str] = []
    for i, (p, period) in enumerate(zip(shape.params, shape.periods, strict=True)):
        v = out[i]
        if not math.isfinite(v):
            raise UsageError(f"--scene: {p.name} = {v} is not a number")
        if p.low <= v <= p.high:
            continue
        if math.isfinite(period):
            w = p.low + (v - p.low) % period
            warnings.append(f"--scene: {p.name} {v:g} {p.unit} taken as {w:g} {p.unit} "
                            f"(a {kind} repeats every {period:g} {p.unit})")
            out[i] = w
            continue
        where = ", the field" if p.name in ("x0", "y0") and p.name not in (prior or {}) else ""
        raise UsageError(f"--scene: {p.name} = {v:g} {p.unit} is outside the {kind} prior "
                         f"({p.name} in {p.low:g} .. {p.high:g} {p.unit}{where}): no mission "
                         f"could find it")
    return out, warnings


# --------------------------------------------------------------------------- output paths


def _existing_ancestor(path: Path) -> Path:
    """The nearest ancestor of ``path`` (``path`` excluded) that exists."""
    p = path.absolute().parent
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe(directory: Path, option: str) -> None:
    """Create and remove a temporary file in ``directory`` (UsageError when that fails)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".ii-write-check-", dir=directory)
    except OSError as exc:
        raise UsageError(f"{option}: cannot write in {directory}: "
                         f"{exc.strerror or exc}") from None
    os.close(fd)
    os.unlink(name)


def _check_parent(path: Path, option: str) -> None:
    """``path``'s parent directory exists and is writable, or can be made (its nearest existing
    ancestor is a writable directory)."""
    parent = path.absolute().parent
    base = parent if parent.exists() else _existing_ancestor(path)
    if not base.is_dir():
        raise UsageError(f"{option}: {base} is a file, not a directory")
    _probe(base, option)


def check_output_file(path: Path | str, option: str, *, may_exist: bool = True) -> None:
    """``path`` can be written as a file: not a directory, not existing unless ``may_exist``,
    in a directory that is (or can be made) writable."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{option}: {p} is a directory; give a file path")
    if p.exists() and not may_exist:
        raise UsageError(f"{option}: {p} exists; choose another path")
    _check_parent(p, option)


def check_output_dir(path: Path | str, option: str) -> None:
    """``path`` is (or can be made) a writable directory."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            raise UsageError(f"{option}: {p} is a file, not a directory")
        _probe(p, option)
        return
    _check_parent(p, option)


def check_port(host: str, port: int, option: str = "--foxglove-port") -> None:
    """A TCP server could listen on ``host``:``port`` now (port 0: any free port; the host
    must resolve).  The socket allows address reuse, as servers do, so only a listener that
    holds the port makes it busy."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        raise UsageError(f"--foxglove-host: cannot resolve {host!r}: {exc}") from None
    family, kind, proto, _name, addr = infos[0]
    with socket.socket(family, kind, proto) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            raise UsageError(f"{option}: cannot listen on {host}:{port}: "
                             f"{exc.strerror or exc}") from None


def parse_plot_steps(text: str | None) -> tuple[int, ...] | None:
    """``--plot-steps N,N,...`` as readings counts (UsageError naming the option)."""
    if not text:
        return None
    try:
        steps = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UsageError(f"--plot-steps: expected readings counts N,N,..., got {text!r}") from None
    bad = [n for n in steps if n < 0]
    if bad:
        raise UsageError(f"--plot-steps: {bad[0]} is not a readings count (>= 0)")
    return steps


def check_outputs(outputs: OutputConfig, config: MissionConfig, *, resume: bool | None = None,
                  paths: Sequence[OutputConfig] | None = None) -> None:
    """Every output of ``outputs`` can be written, before the mission starts: the summary
    file, the figures' directory, the mission log (new unless ``resume``: ``ii ground``'s
    ``--resume``, None where there is none) or its directory, the live view's port;
    ``--plot-steps`` within ``config.max_measurements``.  ``paths``: the outputs whose paths
    to check instead of ``outputs``' (a fleet's, one per instrument)."""
    if outputs.plot_steps:
        over = [n for n in outputs.plot_steps if n > config.max_measurements]
        if over:
            raise UsageError(f"--plot-steps: {over[0]} is beyond --max-measurements "
                             f"{config.max_measurements}")
    for out in paths or (outputs,):
        if out.summary is not None:
            check_output_file(out.summary, "--summary")
        if out.plot_dir is not None:
            check_output_dir(out.plot_dir, "--plot")
        if out.write_log:
            if out.log_path is None:
                check_output_dir(out.log_dir, "--log-dir")
            elif resume and out.log_path.exists():
                if not out.log_path.is_file():
                    raise UsageError(f"--log: {out.log_path} is not a file")
                _check_parent(out.log_path, "--log")
            else:
                if out.log_path.exists() and not out.log_path.is_dir():
                    hint = "" if resume is None else " (--resume continues its mission)"
                    raise UsageError(f"--log: {out.log_path} exists; choose another path{hint}")
                check_output_file(out.log_path, "--log", may_exist=False)
    if outputs.foxglove:
        check_port(outputs.foxglove_host, outputs.foxglove_port)


__all__ = [
    "GROUND_RULES", "MISSION_RULES", "UsageError", "check_mission_id", "check_output_dir",
    "check_output_file", "check_outputs", "check_port", "check_rules", "check_scene",
    "option_name", "parse_plot_steps",
]
