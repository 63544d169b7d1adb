"""The instrument's lease: which ground may command this edge (the fleet's arbiter).

Each instrument has exactly one edge, so the edge decides who commands it.  The lease is held by
one ground at a time, named by the ``sender`` of its messages:

* a ground asks for it with a :class:`~protocol.messages.LeaseRequest` (a query on
  ``ii/<i>/query/lease``; answered by a :class:`~protocol.messages.Lease`), or simply by sending
  a command while nobody holds it -- so a lone ground (``ii ground``, ``ii mission``) acquires
  it without knowing leases exist;
* every command and every lease request of the holder renews it; it expires
  :attr:`LeaseKeeper.lease_s` seconds (default :data:`LEASE_S`, ``ii edge --lease``) after the
  last renewal, or at once when the holder releases it (``LeaseRequest(release=True)``, or the
  :class:`~protocol.messages.MissionStop` that ends its mission); then
  the next ground to ask gets it;
* a command that would act (:mod:`edge.executor`: a new request that passed validation, a
  mission command, a reset, an abort) from any other ground while the lease is held is refused
  with a typed rejection,
  :attr:`~protocol.messages.Reason.LEASE_HELD`, whose message names the holder; it is never
  executed.  A refused command from a ground that held the lease before (a *stale* request:
  e.g. delivered late after a partition, when the lease has passed to another ground) is
  journaled (``lease_refused``, once per request id);
* a mission ended by its holder's MissionStop is journaled (``mission_end``): from then on
  commands and lease requests for it from any other ground are refused (``lease_held``, the
  message says who ended it), so a cut-off former holder, or a worker whose replica missed the
  end, can never take it up again;
* grants and ends (expiry, release) are journaled (``lease``, ``lease_end``; renewals are not:
  they would cost an fsync each), so a restarted edge keeps the same holder, for one full lease
  time from its restart, and goes on counting epochs.

An emergency stop (:class:`~protocol.messages.Abort` with ``emergency=True``) is obeyed from
anyone: safety never waits for a lease.  Other aborts and resets need the lease like any
command.

Times in seconds (the lease clock is monotonic, the journaled times are Unix seconds).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from edge.journal import Journal, JournalWriteError
from protocol.messages import Abort, Lease, LeaseRequest, Message

log = logging.getLogger("edge.lease")

LEASE_S = 3.0
"""Default lease time, s: the lease expires this long after its holder's last renewal."""


class LeaseKeeper:
    """The lease of one edge, journaled in ``journal``; thread-safe.

    ``lease_s``: lease time (s, > 0); ``clock``: monotonic clock (s), for tests.
    """

    def __init__(self, journal: Journal, *, lease_s: float = LEASE_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not lease_s > 0:
            raise ValueError(f"lease: must be > 0 s, got {lease_s}")
        self.journal = journal
        self.lease_s = float(lease_s)
        self._clock = clock
        self._lock = threading.Lock()
        rec = journal.lease
        self._holder = "" if rec is None else str(rec["holder"])
        self._mission = "" if rec is None else str(rec["mission"])
        self._epoch = 0 if rec is None else int(rec["epoch"])
        self._expires = clock() + self.lease_s if rec is not None else 0.0
        if rec is not None:
            log.info("lease of %s (mission %r, epoch %d) kept from the journal for %g s",
                     self._holder, self._mission, self._epoch, self.lease_s)
        self.refused = 0
        """Commands refused because another ground held the lease."""

    # ------------------------------------------------------------------ state

    def _expire(self, now: float) -> None:
        """Called with the lock held: end a lease whose time ran out."""
        if self._holder and now >= self._expires:
            log.warning("lease of %s (epoch %d) expired", self._holder, self._epoch)
            self._end("expired")

    def _end(self, why: str) -> None:
        try:
            self.journal.end_lease(self._epoch, why)
        except JournalWriteError as exc:  # the journal keeps the grant: a restart keeps the
            log.error("lease end not journaled: %s", exc)  # holder one more lease time
        self._holder, self._mission = "", ""

    def _grant(self, sender: str, mission: str, now: float) -> str | None:
        """Called with the lock held: give the free lease to ``sender``; an error text if the
        grant cannot be journaled (then nobody holds it)."""
        try:
            self._epoch = self.journal.grant_lease(sender, mission)
        except JournalWriteError as exc:
            return f"the edge cannot journal a lease grant ({exc})"
        self._holder, self._mission = sender, mission
        self._expires = now + self.lease_s
        log.info("lease granted to %s for mission %r (epoch %d)", sender, mission, self._epoch)
        return None

    @property
    def holder(self) -> str:
        """The ground holding the lease now (``""``: nobody)."""
        with self._lock:
            self._expire(self._clock())
            return self._holder

    @property
    def epoch(self) -> int:
        """The epoch of the last grant."""
        return self._epoch

    def _held_text(self, now: float) -> str:
        return (f"the instrument's lease is held by {self._holder} (mission {self._mission!r}, "
                f"epoch {self._epoch}) for {max(0.0, self._expires - now):.1f} s more unless "
                f"renewed")

    # ------------------------------------------------------------------ intake

    def admit(self, *, sender: str, mission: str, request_ids: tuple[str, ...] = ()) -> str | None:
        """May ``sender`` command the edge now?  None: yes (the lease is acquired when free, or
        renewed); else the text of the ``lease_held`` rejection, naming the holder.  A refused
        sender that held the lease before has its ``request_ids`` journaled as stale."""
        with self._lock:
            now = self._clock()
            self._expire(now)
            ended = self._ended_text(sender, mission)
            if ended:
                self.refused += 1
                self._journal_stale(sender, mission, request_ids)
                return ended
            if not self._holder:
                return self._grant(sender, mission, now)
            if sender == self._holder:
                self._expires = now + self.lease_s
                if mission and mission != self._mission:
                    self._mission = mission
                return None
            self.refused += 1
            self._journal_stale(sender, mission, request_ids)
            return self._held_text(now)

    def _ended_text(self, sender: str, mission: str) -> str:
        """Called with the lock held: the refusal of a command or lease request for a mission
        another ground's MissionStop ended ("" if none)."""
        by = self.journal.ended_missions.get(mission) if mission else None
        if by is None or by == sender:
            return ""
        return f"mission {mission!r} ended (stopped by {by}): nobody else may command it"

    def _journal_stale(self, sender: str, mission: str, request_ids: tuple[str, ...]) -> None:
        """Called with the lock held: journal refused requests of a former holder (stale)."""
        if sender not in self.journal.lease_holders:
            return
        for rid in request_ids:
            try:
                if self.journal.refuse_stale(rid, sender, self._holder, mission):
                    log.warning("stale request %s from %s (a former holder) refused and "
                                "journaled", rid, sender)
            except JournalWriteError as exc:
                log.error("stale request %s not journaled: %s", rid, exc)

    def admit_command(self, msg: Message, request_ids: tuple[str, ...] = ()) -> str | None:
        """:meth:`admit` for a decoded command (an emergency stop is always admitted)."""
        if isinstance(msg, Abort) and msg.emergency:
            return None
        return self.admit(sender=msg.sender, mission=msg.mission, request_ids=request_ids)

    def end_mission(self, sender: str, mission: str) -> bool:
        """``sender``'s MissionStop ended ``mission``: journal it (nobody else may command the
        mission again) and release the lease; True if ``sender`` held it."""
        with self._lock:
            try:
                self.journal.end_mission(mission, sender)
            except JournalWriteError as exc:
                log.error("end of mission %r not journaled: %s", mission, exc)
        return self.release(sender)

    def release(self, sender: str) -> bool:
        """``sender`` gives the lease back (its mission ended); True if it held it."""
        with self._lock:
            self._expire(self._clock())
            if not self._holder or self._holder != sender:
                return False
            log.info("lease released by %s (epoch %d)", sender, self._epoch)
            self._end("released")
            return True

    def request(self, req: LeaseRequest) -> Lease:
        """Answer a lease request: grant, renew, release or refuse (unstamped reply)."""
        with self._lock:
            now = self._clock()
            self._expire(now)
            text = ""
            ended = "" if req.release else self._ended_text(req.sender, req.mission)
            if req.release:
                if self._holder and self._holder == req.sender:
                    log.info("lease released by %s (epoch %d)", self._holder, self._epoch)
                    self._end("released")
                    text = "released"
            elif ended:
                text = ended
            elif not self._holder:
                text = self._grant(req.sender, req.mission, now) or "granted"
            elif self._holder == req.sender:
                self._expires = now + self.lease_s
                self._mission = req.mission or self._mission
                text = "renewed"
            else:
                text = self._held_text(now)
            granted = (bool(self._holder) and self._holder == req.sender and not req.release
                       and not ended)
            return Lease(
                mission=req.mission, request_id=req.request_id, granted=granted,
                holder=self._holder, holder_mission=self._mission,
                ttl_s=max(0.0, self._expires - now) if self._holder else 0.0,
                lease_s=self.lease_s, epoch=self._epoch, message=text[:2000],
            )


__all__ = ["LEASE_S", "LeaseKeeper"]
