"""Opening the edge's journal against its protocol log: what the journal lost, the log still has.

The edge publishes an answer only after journaling it, and fsyncs every answer to its MCAP
protocol log (:mod:`edge.protolog`) before publishing it.  So a journal whose tail was lost --
its last record damaged (torn, truncated on open), the file cut at a record boundary, its last
records removed -- can be checked against the protocol logs written beside it, and
:func:`open_journal` does so on every start:

* every *reading* the logs hold as sent (not a replay) for a request id the journal has no
  answer for is journaled again (marked ``recovered``), so a duplicate of that request is
  answered with the reading that was published and the arm never reads for it a second time;
* a *final rejection* (:data:`edge.executor.ANSWER_REASONS`) is recovered the same way for a
  request the journal holds as accepted and unanswered, when it was sent after the acceptance
  (earlier ones were refusals of an earlier attempt, before the request was accepted);
* answers published before the journal's epoch (its creation, or the last ``--new-journal``)
  belong to another journal and are not recovered.

A journal that is missing, empty or holds nothing but its header, beside protocol logs of the
same instrument holding answers published before it was created, has been replaced: starting
on it would answer those requests again.  :func:`open_journal` refuses it with
:class:`JournalRefusedError` (one line naming ``--new-journal``), unless the operator passes
``new_journal=True``: the journal (which must hold no records) then gets a ``new_journal``
record, and the old answers are left alone for good.  A damaged journal (garbage) raises
:class:`~edge.journal.JournalCorruptError` as usual, before anything is written.

Without a protocol log (``--no-log``) none of this is possible: the journal alone is the record.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from edge.executor import ANSWER_REASONS
from edge.journal import (
    Journal,
    JournalCorruptError,
    JournalError,
    corrupt_message,
    scan_journal,
)
from edge.protolog import read_sent
from protocol.errors import ProtocolError
from protocol.keys import keys
from protocol.messages import Reading, Rejection, decode

log = logging.getLogger("edge.recovery")


class JournalRefusedError(JournalError):
    """The journal does not match the protocol log beside it (see the module docstring)."""


@dataclass(frozen=True)
class Recovery:
    """What :func:`open_journal` found: the protocol logs read, the request ids whose answers it
    journaled again, and notes (logs cut short, foreign logs)."""

    logs: tuple[Path, ...] = ()
    recovered: tuple[str, ...] = ()
    notes: tuple[str, ...] = field(default=())


@dataclass(frozen=True)
class _Logged:
    msg: Reading | Rejection
    path: Path


@dataclass(frozen=True)
class _JournalFile:
    exists: bool
    epoch: float | None
    acknowledged: bool
    history: int


def _inspect(path: Path) -> _JournalFile:
    """The journal file read-only: raises JournalCorruptError like :class:`Journal` would."""
    if not path.exists():
        return _JournalFile(False, None, False, 0)
    data = path.read_bytes()
    scan = scan_journal(data)
    bad = scan.corrupt
    if bad is not None:
        raise JournalCorruptError(corrupt_message(path, scan, bad), path=path, offset=bad.offset)
    created = acknowledged = None
    history = 0
    for fr in scan.frames:
        t = fr.record.get("t")
        if t == "header":
            c = fr.record.get("created")
            created = float(c) if isinstance(c, int | float) else None
        elif t == "new_journal":
            acknowledged = float(fr.record.get("time", 0.0))
        else:
            history += 1
    times = [x for x in (created, acknowledged) if x is not None]
    return _JournalFile(True, max(times) if times else None, acknowledged is not None, history)


def _logged_answers(logs: Sequence[Path], instrument: str) -> tuple[list[_Logged], list[str]]:
    k = keys(instrument)
    answers: list[_Logged] = []
    notes: list[str] = []
    for path in logs:
        got = read_sent(path, {k.data_reading, k.data_rejection})
        if got.instrument is not None and got.instrument != instrument:
            notes.append(f"protocol log {path} is instrument {got.instrument!r}'s; ignored")
            continue
        if not got.complete:
            notes.append(f"protocol log {path} ends early ({got.problem}); "
                         f"{len(got.messages)} answer(s) read")
        for _key, data in got.messages:
            try:
                msg = decode(data, (Reading, Rejection))
            except ProtocolError:
                continue
            if msg.replay or not msg.request_id:
                continue
            if isinstance(msg, Rejection) and msg.reason not in ANSWER_REASONS:
                continue
            answers.append(_Logged(msg, path))  # type: ignore[arg-type]
    return answers, notes


def open_journal(path: str | os.PathLike, *, instrument: str, logs: Sequence[Path] = (),
                 new_journal: bool = False, fsync: bool = True) -> tuple[Journal, Recovery]:
    """Open the journal at ``path`` for ``instrument`` against its protocol ``logs`` (oldest
    first; :func:`edge.protolog.protocol_log_paths`), refusing a replaced journal and
    journaling again the answers it lost (see the module docstring).

    Raises :class:`JournalRefusedError`, :class:`~edge.journal.JournalCorruptError` or
    :class:`~edge.journal.JournalWriteError` before the edge does any work.
    """
    path = Path(path)
    jf = _inspect(path)
    if new_journal and jf.history:
        raise JournalRefusedError(
            f"--new-journal: journal {path} already holds {jf.history} record(s); a journal is "
            "never overwritten: move it away first"
        )
    answers, notes = _logged_answers(logs, instrument)
    if not new_journal and not jf.acknowledged and not jf.history:
        older = [a for a in answers if jf.epoch is None or a.msg.time < jf.epoch]
        if older:
            state = ("missing" if not jf.exists else
                     "empty" if jf.epoch is None else "only a header")
            last = older[-1]
            raise JournalRefusedError(
                f"journal {path} is {state}, but protocol log {last.path} holds "
                f"{len(older)} answer(s) this edge published before it (the last for request "
                f"{last.msg.request_id}): starting afresh would answer those requests again; "
                "restore the journal, or pass --new-journal to start a new one anyway"
            )
    journal = Journal(path, fsync=fsync)
    try:
        if new_journal:
            journal.acknowledge_new()
        recovered = _recover(journal, answers)
    except BaseException:
        journal.close()
        raise
    return journal, Recovery(tuple(logs), tuple(recovered), tuple(notes))


def _recover(journal: Journal, answers: list[_Logged]) -> list[str]:
    epoch = journal.epoch
    done: list[str] = []
    answered = journal.answered_ids()
    for a in answers:
        msg = a.msg
        rid = msg.request_id
        if rid in answered or (epoch is not None and msg.time < epoch):
            continue
        if isinstance(msg, Reading):
            journal.answer(msg, target=(msg.target_x, msg.target_y), recovered=True)
        else:
            acc = journal.accepted_of(rid)
            if acc is None or msg.time < acc.t_received:
                continue
            journal.answer(msg, recovered=True)
        answered.add(rid)
        done.append(rid)
        log.warning("journal %s lacked the answer to %s (%s): recovered from protocol log %s",
                    journal.path, rid, msg.KIND, a.path)
    return done
