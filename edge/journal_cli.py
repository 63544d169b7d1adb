"""The actions of ``python -m edge journal check|dump|salvage PATH`` (also ``ii journal ...``;
the arguments are parsed in :mod:`edge.__main__`): inspect a journal, print to stdout/stderr and
return the exit code.

* ``check PATH``: verify every frame; prints one summary line.  Exit 0 if the edge can open the
  file (intact, or only a torn last record, which the edge truncates on open; said so), 1 if it
  is damaged elsewhere (the edge refuses it; every damaged range is listed with its offset).
* ``dump PATH``: every intact record as one JSON line ``{"offset", "size", "record"}`` on stdout
  (a journaled message, ``record.msg``, decoded to its msgpack map; other bytes as hex); damaged
  ranges go to stderr, and make the exit code 1.
* ``salvage PATH [--output NEW]``: copy every intact record into the new file ``NEW`` (default
  ``PATH.salvaged``), never in place and never over an existing file (exit 2).

Read-only on ``PATH`` in every case.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

import msgpack

from edge.journal import JournalScan, check_journal, corrupt_message, salvage_journal


def _jsonable(value: Any, key: str = "") -> Any:
    if isinstance(value, bytes):
        if key == "msg":
            try:
                return _jsonable(msgpack.unpackb(value, raw=False))
            except Exception:  # noqa: BLE001 - shown as hex instead
                pass
        return value.hex()
    if isinstance(value, dict):
        return {str(k): _jsonable(v, str(k)) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def _summary(scan: JournalScan) -> str:
    kinds: dict[str, int] = {}
    accepted: set[str] = set()
    answered: set[str] = set()
    readings = conflicts = 0
    for f in scan.frames:
        t = f.record.get("t")
        kinds[t] = kinds.get(t, 0) + 1
        if t == "accepted":
            accepted.add(f.record.get("rid"))
        elif t == "answer":
            answered.add(f.record.get("rid"))
            readings += f.record.get("kind") == "reading"
        elif t == "conflict":
            conflicts += 1
    pending = len(accepted - answered)
    return (f"{len(scan.frames)} records ({scan.size} bytes): {readings} readings, "
            f"{len(answered) - readings} other answers, {pending} pending, "
            f"{conflicts} conflicts")


def check(path: Path) -> int:
    """``ii journal check PATH``: print one summary line (and every damaged range)."""
    try:
        return _check(path)
    except OSError as exc:
        return _unreadable(path, exc)


def dump(path: Path) -> int:
    """``ii journal dump PATH``: every intact record as a JSON line; damage on stderr."""
    try:
        return _dump(path)
    except BrokenPipeError:  # e.g. `ii journal dump PATH | head`
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except OSError as exc:
        return _unreadable(path, exc)


def salvage(path: Path, output: Path | None = None) -> int:
    """``ii journal salvage PATH [--output NEW]``: copy every intact record into a new file."""
    try:
        return _salvage(path, output)
    except OSError as exc:
        return _unreadable(path, exc)


def _unreadable(path: Path, exc: OSError) -> int:
    print(f"ii journal: cannot read {path}: {exc.strerror or exc}", file=sys.stderr)
    return 2


def _check(path: Path) -> int:
    scan = check_journal(path)
    bad = scan.corrupt
    if bad is None:
        torn = scan.torn
        state = "intact" if torn is None else (
            f"a torn last record ({torn.size} bytes at byte {torn.offset}: {torn.what}), which "
            "the edge truncates when it opens the journal")
        print(f"journal {path}: {state}; {_summary(scan)}")
        return 0
    print(f"journal {path}: DAMAGED: {corrupt_message(path, scan, bad)}; {_summary(scan)}")
    for d in scan.damage:
        print(f"  damaged bytes [{d.offset}, {d.end}) at byte {d.offset}: {d.what}"
              + (" (torn last record)" if d.torn else ""))
    print(f"  the edge refuses this journal; copy its valid records out with "
          f"`ii journal salvage {path}`")
    return 1


def _dump(path: Path) -> int:
    scan = check_journal(path)
    for f in scan.frames:
        print(json.dumps({"offset": f.offset, "size": f.size, "record": _jsonable(f.record)}))
    for d in scan.damage:
        print(f"journal {path}: damaged bytes [{d.offset}, {d.end}) at byte {d.offset}: "
              f"{d.what}" + (" (torn last record)" if d.torn else ""), file=sys.stderr)
    return 1 if scan.damage else 0


def _salvage(path: Path, output: Path | None) -> int:
    out = output or path.with_name(path.name + ".salvaged")
    try:
        res = salvage_journal(path, out)
    except FileExistsError as exc:
        print(f"ii journal: {out} exists ({exc}); salvage writes a new file, never over one",
              file=sys.stderr)
        return 2
    skipped = ", ".join(f"{d.size} bytes at byte {d.offset} ({d.what})" for d in res.skipped)
    print(f"salvaged {res.records} records ({res.bytes} bytes) of {path} into {out}"
          + (f"; skipped {skipped}" if skipped else "; nothing was damaged")
          + ("; wrote a new header (the original was lost)" if res.header_added else ""))
    return 0
