"""JSON Schemas of the ground's records: the mission log's ``/mission/*`` records (msgpack),
the Foxglove ``/plot/*`` channels (JSON) and the summary file.

The files are ``ground/schemas/<name>.json``.  Every record's but the summary's is written from
its TypedDict in :mod:`ground.records` by :func:`generate` (``python -m ground.logs.schemas``
rewrites them; ``tests/test_schemas.py`` checks they are up to date and that real records pass
them).  The summary's, ``summary.json``, is written by hand: it is a published contract whose
versions 1 and 2 it must both accept.  The protocol messages' schemas are beside
``protocol/`` (:mod:`protocol.schema`).  The plot channels' schemas are also registered with
their channels in the log and the live view (:data:`PLOT_SCHEMAS`).
"""

from __future__ import annotations

import sys
from functools import cache
from pathlib import Path
from typing import Any

from ground import records as R
from protocol.schema import dump, load, typed_dict_schema

SCHEMA_DIR = Path(__file__).resolve().parents[1] / "schemas"
"""``ground/schemas``."""

RECORDS: dict[str, tuple[str, type]] = {
    "mission.config": (R.TOPIC_CONFIG, R.ConfigRecord),
    "mission.step": (R.TOPIC_STEP, R.StepRecord),
    "mission.reading": (R.TOPIC_READING, R.ReadingRecord),
    "mission.result": (R.TOPIC_RESULT, R.ResultRecord),
    "mission.event": (R.TOPIC_EVENT, R.EventRecord),
    "plot.posterior": (R.TOPIC_PLOT_POSTERIOR, R.PlotPosterior),
    "plot.reading": (R.TOPIC_PLOT_READING, R.PlotReading),
    "export.unconverted": (R.TOPIC_UNCONVERTED, R.UnconvertedRecord),
}
"""Schema name -> (topic, TypedDict) of every generated schema."""

PLOT_SCHEMAS: dict[str, str] = {R.TOPIC_PLOT_POSTERIOR: "intelligent_instrument.PlotPosterior",
                                R.TOPIC_PLOT_READING: "intelligent_instrument.PlotReading"}
"""JSON channel topic -> the schema name it is registered under (encoding ``jsonschema``)."""

SUMMARY = "summary"
"""Name of the summary's (hand-written) schema."""


def schema_file(name: str) -> Path:
    """The file of schema ``name`` (``mission.step``, ``plot.reading``, ``summary``, ...)."""
    return SCHEMA_DIR / f"{name}.json"


@cache
def schema(name: str) -> dict[str, Any]:
    """Schema ``name`` as read from its file (read once)."""
    return load(schema_file(name))


def topic_schema(topic: str) -> dict[str, Any] | None:
    """The schema of the records on ``topic`` (None for a topic without one)."""
    for name, (t, _td) in RECORDS.items():
        if t == topic:
            return schema(name)
    return None


@cache
def schema_bytes(name: str) -> bytes:
    """Schema ``name``'s file bytes (what a channel registers)."""
    return schema_file(name).read_bytes()


def plot_schema(topic: str) -> tuple[str, bytes] | None:
    """(schema name, JSON Schema bytes) of a ``/plot/*`` channel, or None."""
    if topic not in PLOT_SCHEMAS:
        return None
    name = next(n for n, (t, _td) in RECORDS.items() if t == topic)
    return PLOT_SCHEMAS[topic], schema_bytes(name)


def generate() -> dict[str, dict[str, Any]]:
    """Every generated schema by name, from :mod:`ground.records`."""
    return {name: typed_dict_schema(td, title=f"{topic} ({td.__name__})")
            for name, (topic, td) in RECORDS.items()}


def main() -> int:
    """``python -m ground.logs.schemas``: rewrite the generated files of ``ground/schemas``."""
    SCHEMA_DIR.mkdir(exist_ok=True)
    for name, s in generate().items():
        schema_file(name).write_text(dump(s))
        print(schema_file(name))
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["PLOT_SCHEMAS", "RECORDS", "SCHEMA_DIR", "SUMMARY", "generate", "plot_schema",
           "schema", "schema_bytes", "schema_file", "topic_schema"]
