"""Recovery: rewrite a mission log cut short by a crash into a complete MCAP file.

:func:`recover` copies every complete record (read with :func:`ground.logs.reader.scan`) into a
new file and writes what the crash left out: data end, summary with schemas, channels,
statistics, chunk and metadata indexes, and the footer.  :func:`copy_records` is the copy; the
writer's resume (:meth:`ground.logs.writer.MissionLogWriter.resume`) uses it too.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from mcap.writer import CompressionType, Writer

from ground.logs.reader import RecordScan, scan
from ground.records import LIBRARY, PROFILE, TOPIC_READING


def fsync_dir(path: Path) -> None:
    """fsync the directory holding ``path`` so the file's directory entry is durable."""
    try:
        fd = os.open(path.parent or Path("."), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@dataclass
class CopiedIds:
    """What :func:`copy_records` registered in the target writer, for a writer going on.

    ``schemas``: (name, encoding, data) -> schema id; ``channels``: topic -> channel id;
    ``messages``: topic -> number of messages copied.
    """

    schemas: dict[tuple[str, str, bytes], int] = field(default_factory=dict)
    channels: dict[str, int] = field(default_factory=dict)
    messages: dict[str, int] = field(default_factory=dict)


def copy_records(s: RecordScan, writer: Writer) -> CopiedIds:
    """Copy schemas, channels, messages, metadata and attachments of ``s`` into ``writer``.

    Ids are remapped to the ones ``writer`` assigns; times and sequence numbers are kept.
    Returns the new ids (see :class:`CopiedIds`).
    """
    ids = CopiedIds()
    schema_map: dict[int, int] = {0: 0}
    for sid, sc in sorted(s.schemas.items()):
        new = writer.register_schema(name=sc.name, encoding=sc.encoding, data=sc.data)
        schema_map[sid] = new
        ids.schemas[(sc.name, sc.encoding, bytes(sc.data))] = new
    chan_map: dict[int, int] = {}
    for cid, ch in sorted(s.channels.items()):
        new = writer.register_channel(
            topic=ch.topic, message_encoding=ch.message_encoding,
            schema_id=schema_map.get(ch.schema_id, 0), metadata=dict(ch.metadata),
        )
        chan_map[cid] = new
        ids.channels[ch.topic] = new
    topic_of = {cid: ch.topic for cid, ch in s.channels.items()}
    for md in s.metadata:
        writer.add_metadata(md.name, dict(md.metadata))
    for at in s.attachments:
        writer.add_attachment(create_time=at.create_time, log_time=at.log_time, name=at.name,
                              media_type=at.media_type, data=at.data)
    for m in s.messages:
        writer.add_message(channel_id=chan_map[m.channel_id], log_time=m.log_time,
                           publish_time=m.publish_time, data=m.data, sequence=m.sequence)
        t = topic_of[m.channel_id]
        ids.messages[t] = ids.messages.get(t, 0) + 1
    return ids


@dataclass(frozen=True)
class RecoveryReport:
    """Outcome of :func:`recover`: what was kept and why reading stopped."""

    source: Path
    target: Path
    was_complete: bool
    error: str | None
    messages: int
    channels: int
    schemas: int
    metadata: int
    attachments: int
    readings: int
    bytes_read: int  # size of the source file

    def describe(self) -> str:
        """One human-readable paragraph."""
        state = "complete" if self.was_complete else f"truncated ({self.error})"
        return (
            f"{self.source}: {state}, {self.bytes_read} bytes; wrote {self.target} with "
            f"{self.messages} messages ({self.readings} readings) on {self.channels} channels, "
            f"{self.schemas} schemas, {self.metadata} metadata, {self.attachments} attachments"
        )


def recover(broken: str | os.PathLike, fixed: str | os.PathLike) -> RecoveryReport:
    """Rewrite a (possibly truncated) MCAP file into a complete one.

    Every complete record of ``broken`` is copied to ``fixed`` (written to a temporary file,
    fsynced, then renamed, so ``fixed`` may equal ``broken``), followed by data end, summary
    (schemas, channels, statistics, chunk and metadata indexes, summary offsets) and footer.
    Returns a :class:`RecoveryReport`.  Raises ``ValueError`` if ``broken`` is not MCAP at all.
    """
    broken, fixed = Path(broken), Path(fixed)
    s = scan(broken)
    fixed.parent.mkdir(parents=True, exist_ok=True)
    tmp = fixed.with_name(fixed.name + ".recover-tmp")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        h = s.header
        w.start(profile=h.profile if h else PROFILE, library=h.library if h else LIBRARY)
        copy_records(s, w)
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, fixed)
    fsync_dir(fixed)
    reading_cids = {cid for cid, ch in s.channels.items() if ch.topic == TOPIC_READING}
    return RecoveryReport(
        source=broken, target=fixed, was_complete=s.complete, error=s.error,
        messages=len(s.messages), channels=len(s.channels), schemas=len(s.schemas),
        metadata=len(s.metadata), attachments=len(s.attachments),
        readings=sum(1 for m in s.messages if m.channel_id in reading_cids),
        bytes_read=s.bytes_total,
    )
