"""The JSON Schemas shipped for every record: up to date with the typed definitions they are
written from, passed by real records (a mission log written by a real mission, the messages an
edge's executor really sends), failed by broken ones, and read the same by our small validator
(:mod:`protocol.schema`) and by the ``jsonschema`` package.  Also the Foxglove layout file."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import jsonschema
import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from mcap.reader import make_reader
from test_protocol import any_message

from edge.executor import Executor
from edge.journal import Journal
from edge.sim_driver import SimDriver
from ground import records as R
from ground.logs import schemas as gs
from ground.logs.writer import MissionLogWriter
from ground.mission.config import MissionConfig
from ground.mission.loop import run_mission
from ground.mission.sources import SceneSource, simulated_scene
from ground.mission.summary import build_summary, summary_schema, validate_summary
from ground.views import layout
from ground.views.display import FoxgloveChannels
from protocol import schema as ps
from protocol.messages import (
    KINDS,
    Abort,
    MeasureBatch,
    MeasureRequest,
    MissionStart,
    Reset,
    Sequencer,
    Target,
    encode,
)
from sim.scene import CircleShape, Scene

SCENE = {"shape": "circle", "params": {"x0": 12.0, "y0": 17.0, "r": 4.0}}


def _both(value, schema) -> tuple[list[str], list[str]]:
    """(our validator's errors, jsonschema's)."""
    ours = ps.errors(value, schema)
    theirs = [e.message for e in jsonschema.Draft202012Validator(schema).iter_errors(value)]
    return ours, theirs


def _valid(value, schema) -> None:
    ours, theirs = _both(value, schema)
    assert ours == [] and theirs == [], (ours, theirs)


def _invalid(value, schema, says: str) -> None:
    ours, theirs = _both(value, schema)
    assert ours and theirs, (ours, theirs)
    assert any(says in e for e in ours), ours


# --------------------------------------------------------------------------- the files


def test_the_schema_files_are_what_the_typed_definitions_say() -> None:
    for kind, schema in ps.message_schemas().items():
        assert ps.message_schema_file(kind).read_text() == ps.dump(schema), (
            f"protocol/schemas/{kind}.json is stale: run python -m protocol.schema")
    assert set(p.stem for p in ps.SCHEMA_DIR.glob("*.json")) == set(KINDS)
    for name, schema in gs.generate().items():
        assert gs.schema_file(name).read_text() == ps.dump(schema), (
            f"ground/schemas/{name}.json is stale: run python -m ground.logs.schemas")
    files = [*ps.SCHEMA_DIR.glob("*.json"), *gs.SCHEMA_DIR.glob("*.json")]
    assert len(files) == len(KINDS) + len(gs.RECORDS) + 1  # + the hand-written summary
    for f in files:
        jsonschema.Draft202012Validator.check_schema(json.loads(f.read_text()))


# --------------------------------------------------------------------------- protocol


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(any_message)
def test_every_message_the_protocol_can_encode_passes_its_schema(msg) -> None:
    wire = msgpack.unpackb(encode(msg), raw=False)
    _valid(wire, ps.load(ps.message_schema_file(msg.KIND)))


def test_the_messages_an_edge_really_sends_and_receives_pass_their_schemas(
        tmp_path: Path) -> None:
    sent: list = []
    scene = Scene(CircleShape(12.0, 17.0, 4.0))
    ex = Executor(SimDriver(scene, seed=1), Journal(tmp_path / "j"), publish=sent.append)
    ex.start()
    seq = Sequencer("ground/sim")
    commands = [
        seq.stamp(MissionStart(request_id="m1.start", note="schemas"), mission="m1"),
        seq.stamp(MeasureRequest(request_id="m1.r00000", x=12.0, y=17.0), mission="m1"),
        seq.stamp(MeasureRequest(request_id="m1.r00001", x=200.0, y=1.0), mission="m1"),
        seq.stamp(MeasureBatch(points=(Target(request_id="m1.b0", x=3.0, y=4.0),
                                       Target(request_id="m1.b1", x=5.0, y=6.0))),
                  mission="m1"),
        seq.stamp(Abort(request_id="m1.abort"), mission="m1"),
        seq.stamp(Reset(request_id="m1.reset"), mission="m1"),
    ]
    try:
        for c in commands:
            ex.handle(c.KIND, encode(c))
            ex.wait_idle()
        sent.append(ex.status())
    finally:
        ex.stop()
    kinds = {m.KIND for m in sent}
    assert {"reading", "rejection", "status"} <= kinds, kinds
    for m in [*commands, *sent]:
        _valid(msgpack.unpackb(encode(m), raw=False), ps.load(ps.message_schema_file(m.KIND)))


def test_a_broken_message_fails_its_schema() -> None:
    wire = msgpack.unpackb(encode(MeasureRequest(request_id="r1", x=1.0, y=2.0)), raw=False)
    schema = ps.load(ps.message_schema_file("measure"))
    for change, says in [
        (lambda w: w.pop("x"), "missing field 'x'"),
        (lambda w: w.update(extra=1), "unexpected field 'extra'"),
        (lambda w: w.update(x="1"), "expected number, got string"),
        (lambda w: w.update(v=2), "must be 1"),
        (lambda w: w.update(motion="fly"), "is not one of"),
        (lambda w: w.update(request_id="a b"), "does not match"),
        (lambda w: w.update(seq=-1), "below the minimum"),
    ]:
        broken = copy.deepcopy(wire)
        change(broken)
        _invalid(broken, schema, says)


# --------------------------------------------------------------------------- mission records


@pytest.fixture(scope="module")
def mission_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """A real mission (4 readings) written to a log with the display channels, and its
    summary."""
    path = tmp_path_factory.mktemp("schemas") / "m.mcap"
    scene = simulated_scene("circle", (12.0, 17.0, 4.0))
    config = MissionConfig(seed=3, max_measurements=4, n_live=60, confirm_n_live=0,
                           scene=scene.describe())
    writer = MissionLogWriter(path, scene=scene.describe(), channels=[FoxgloveChannels()],
                              fsync=False)
    result = run_mission(config, SceneSource(scene, seed=3), [writer])
    writer.close()
    return path, build_summary(result, scene)


def test_every_record_of_a_real_mission_log_passes_its_schema(mission_log) -> None:
    path, _ = mission_log
    seen: dict[str, int] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            s = gs.topic_schema(channel.topic)
            if s is None:
                continue
            if channel.message_encoding == "json":
                rec = json.loads(message.data)
                # the plot channels carry their JSON Schema in the log
                assert schema is not None and schema.encoding == "jsonschema"
                assert schema.name == gs.PLOT_SCHEMAS[channel.topic]
                assert json.loads(schema.data) == s
            else:
                rec = msgpack.unpackb(message.data, raw=False)
            _valid(rec, s)
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    for topic in (R.TOPIC_CONFIG, R.TOPIC_STEP, R.TOPIC_READING, R.TOPIC_RESULT,
                  R.TOPIC_PLOT_POSTERIOR, R.TOPIC_PLOT_READING):
        assert seen.get(topic), f"no {topic} record checked"


def test_a_broken_step_record_fails_its_schema(mission_log) -> None:
    path, _ = mission_log
    with open(path, "rb") as f:
        step = next(msgpack.unpackb(m.data) for _s, c, m in make_reader(f).iter_messages()
                    if c.topic == R.TOPIC_STEP)
    step["sd"] = ["wide"] * len(step["sd"])
    _invalid(step, gs.topic_schema(R.TOPIC_STEP), "expected number, got string")


# --------------------------------------------------------------------------- the summary


def _v2(summary: dict) -> dict:
    """The version 2 shape (issue 12): sensor parameters in the estimate, a model check,
    calibration marks."""
    s = copy.deepcopy(summary)
    s["version"] = 2
    s["estimate"]["params"]["sigma"] = {"mean": 0.1, "sd": 0.01, "lo95": 0.08, "hi95": 0.12,
                                        "unit": "", "tolerance": 0.05, "settled": True}
    s["model_check"] = {"statistic": 3.9, "p_value": 0.4, "level": 0.01, "n": 4,
                        "misfit": False, "prior_boundary": [], "ok": True, "advice": ""}
    s["measurements"][0]["calibration"] = True
    s["stop_reason"] = "model_misfit"
    return s


def test_the_summary_schema_takes_versions_1_and_2_and_validate_summary_uses_it(
        mission_log) -> None:
    _, summary = mission_log
    schema = summary_schema()
    _valid(summary, schema)
    validate_summary(summary)
    _valid(_v2(summary), schema)
    no_check = _v2(summary)
    del no_check["model_check"]
    _invalid(no_check, schema, "missing field 'model_check'")
    v1_misfit = copy.deepcopy(summary)  # version 1 has no model check, nor its stop reasons
    v1_misfit["version"] = 1
    v1_misfit.pop("model_check", None)
    v1_misfit["stop_reason"] = "model_misfit"
    _invalid(v1_misfit, schema, "is not one of")
    broken = copy.deepcopy(summary)
    broken["measurements"][1]["x"] = "3 cm"
    _invalid(broken, schema, "measurements[1].x: expected number, got string")
    with pytest.raises(ValueError, match=r"summary\.measurements\[1\]\.x: expected number"):
        validate_summary(broken)
    broken = copy.deepcopy(summary)
    broken["estimate"]["params"]["x0"]["sd"] = None
    with pytest.raises(ValueError, match=r"summary\.estimate\.params\.x0\.sd: expected number"):
        validate_summary(broken)


def test_our_validator_reads_the_schema_keywords_as_jsonschema_does() -> None:
    schema = {
        "type": "object", "required": ["a"], "additionalProperties": False,
        "properties": {
            "a": {"anyOf": [{"type": "null"}, {"$ref": "#/$defs/pt"}]},
            "b": {"type": "array", "items": {"type": "integer", "minimum": 0}, "maxItems": 2},
            "c": {"type": "string", "pattern": "^[a-z]+$", "maxLength": 3},
            "d": {"enum": [1, 2]},
        },
        "allOf": [{"if": {"properties": {"d": {"const": 2}}, "required": ["d"]},
                   "then": {"required": ["b"]}}],
        "$defs": {"pt": {"type": "object", "required": ["x"],
                         "properties": {"x": {"type": "number"}}}},
    }
    for good in ({"a": None}, {"a": {"x": 1}}, {"a": None, "b": [0, 3], "d": 2},
                 {"a": {"x": 1.5, "y": "any"}, "c": "abc", "d": 1}):
        _valid(good, schema)
    for bad, says in [({}, "missing field 'a'"), ({"a": {"y": 1}}, "missing field 'x'"),
                      ({"a": None, "b": [-1]}, "below the minimum"),
                      ({"a": None, "b": [1, 2, 3]}, "more than 2 items"),
                      ({"a": None, "c": "ABC"}, "does not match"),
                      ({"a": None, "c": "abcd"}, "longer than 3"),
                      ({"a": None, "d": 3}, "is not one of"),
                      ({"a": None, "d": 2}, "missing field 'b'"),
                      ({"a": None, "e": 1}, "unexpected field 'e'"),
                      ({"a": True}, "expected null")]:
        _invalid(bad, schema, says)
    assert ps.errors({"a": {"x": float("nan")}}, schema) == ["value.a.x: nan is not a finite "
                                                             "number"]


# --------------------------------------------------------------------------- the layout


def test_the_foxglove_layout_file_is_up_to_date_and_names_only_topics_that_are_sent() -> None:
    text = layout.LAYOUT_FILE.read_text()
    assert text == layout.layout_json(), "run python -m ground.views.layout"
    d = json.loads(text)
    panels: list[dict] = []

    def walk(node) -> None:
        if isinstance(node, dict):
            if node.get("type") == "panel":
                panels.append(node)
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(d["content"])
    kinds = [p["panelType"] for p in panels]
    assert kinds.count("ThreeDee") == 2 and kinds.count("Plot") == 3, kinds
    topics = set()
    for p in panels:
        topics |= set(p["config"].get("topics", {}))
        for series in p["config"].get("paths", []):
            topics.add("/" + series["value"].split("/", 1)[1].split(".")[0])
        if "topicPath" in p["config"]:
            topics.add(p["config"]["topicPath"])
    assert topics <= set(R.DISPLAY_TOPICS) and R.TOPIC_ENTROPY in topics, topics
    assert R.TOPIC_ENTROPY_POINTS not in topics and R.TOPIC_JOINTS not in topics
