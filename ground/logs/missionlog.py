"""MCAP mission logs: the file format, and the public names of the writer, reader and recovery.

A mission log is one MCAP file.  It holds, on ``msgpack`` channels (schemaless: the MCAP registry's
``msgpack`` message encoding with schema id 0), the records of :mod:`ground.records`:

* ``/mission/config`` -- once at the start: mission id, configuration (with the seed), software
  versions, start time (UTC), the simulated scene (:class:`~ground.records.ConfigRecord`);
* ``/mission/step`` -- the ground's reasoning at every step (plain data of
  ``ground.mission.loop.Step``: posterior mean/sd per parameter, log evidence per model, the K
  posterior hypotheses, the candidate points with their entropy, the chosen point, the stopping
  decision, timings; :class:`~ground.records.StepRecord`);
* ``/mission/reading`` -- every reading the ground accepted (``n`` = 1, 2, ... plus the
  measurement's fields: value, requested and reached point in cm, extras;
  :class:`~ground.records.ReadingRecord`);
* ``/mission/result`` -- once at the end (:class:`~ground.records.ResultRecord`);
* ``/mission/event`` -- notes such as "resumed from a log" (:class:`~ground.records.EventRecord`);
* ``/protocol/<side>/<direction>/<key>`` -- every protocol message a side sent or received, byte
  for byte (the protocol's own msgpack bytes), MCAP ``sequence`` = the message's ``seq`` (mod 2**32)
  and ``publish_time`` = the sender's ``time`` stamp.

Next to them, the channels of the writer's plug-ins (:class:`~ground.logs.writer.LogChannels`):
``ii mission`` plugs in the Foxglove display channels (``ground.views.display.FoxgloveChannels``,
foxglove-sdk's own protobuf schemas) so a person can open the file in Foxglove.  Every MCAP
message has ``log_time`` = wall clock when written (ns since the Unix epoch); the config is also
stored as an MCAP metadata record ``mission`` (:class:`~ground.records.MissionMetadata`).

The code is in :mod:`ground.logs.writer` (:class:`MissionLogWriter`, crash-safe, a mission
observer; resume), :mod:`ground.logs.reader` (:func:`scan`, :func:`load_mission`, tolerant of a
truncated file; old spellings upgraded), :mod:`ground.logs.recover` (:func:`recover`),
:mod:`ground.logs.export` (:func:`export_json`: a copy with JSON channels) and
:mod:`ground.logs.codec` (plain data, msgpack, :func:`compare_records`); this module gathers
their public names.  Everything is plain data in, plain data out: msgpack maps of
str/int/float/bool/list/bytes.
"""

from ground.logs.codec import IGNORED_KEYS, compare_records, pack, plain, unpack
from ground.logs.export import ExportReport, export_json
from ground.logs.reader import (
    MCAP_MAGIC,
    MissionLog,
    RecordScan,
    iter_topic,
    load_mission,
    read_readings,
    scan,
    upgrade_record,
)
from ground.logs.recover import RecoveryReport, recover
from ground.logs.writer import (
    EncodedMessage,
    LogChannels,
    MissionLogWriter,
    default_log_path,
    new_mission_id,
    protocol_topic,
    software_versions,
)
from ground.records import (
    MISSION_TOPICS,
    PROTOCOL_PREFIX,
    TOPIC_CONFIG,
    TOPIC_EVENT,
    TOPIC_READING,
    TOPIC_RESULT,
    TOPIC_STEP,
    reading_point,
)

__all__ = [
    "IGNORED_KEYS", "MCAP_MAGIC", "MISSION_TOPICS", "PROTOCOL_PREFIX", "TOPIC_CONFIG",
    "TOPIC_EVENT", "TOPIC_READING", "TOPIC_RESULT", "TOPIC_STEP", "EncodedMessage",
    "ExportReport", "LogChannels", "MissionLog", "MissionLogWriter", "RecordScan",
    "RecoveryReport", "compare_records", "default_log_path", "export_json", "iter_topic",
    "load_mission", "new_mission_id", "pack", "plain", "protocol_topic", "read_readings",
    "reading_point", "recover", "scan", "software_versions", "unpack", "upgrade_record",
]
