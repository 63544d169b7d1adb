"""``ii log export``: a copy of a mission log whose msgpack channels are JSON with JSON Schemas,
so that readers other than ours decode every channel.  The log is a real ``ii mission``'s
(router, edge and ground processes, so its ``/protocol/*`` channels hold the real wire bytes);
the copy is checked with the ``jsonschema`` package against the schemas it carries, read back by
our reader and replayed."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from ground.logs.missionlog import MissionLogWriter, export_json, load_mission
from ground.mission.config import MissionConfig
from protocol.messages import MeasureRequest, encode

II = [sys.executable, "-m", "ground"]


@pytest.fixture(scope="module")
def mission_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The log of a real 5-reading ``ii mission`` (three processes over Zenoh)."""
    path = tmp_path_factory.mktemp("export") / "m.mcap"
    p = subprocess.run([*II, "mission", "--seed", "3", "--max-measurements", "5", "--n-live",
                        "60", "--confirm-n-live", "0", "--quiet", "--log", str(path)],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    return path


def _channels(path: Path) -> dict[str, tuple[str, str, str, bytes, list[bytes]]]:
    """topic -> (message encoding, schema name, schema encoding, schema bytes, messages)."""
    out: dict[str, tuple[str, str, str, bytes, list[bytes]]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            out[ch.topic] = (ch.message_encoding, sc.name if sc else "",
                             sc.encoding if sc else "", bytes(sc.data) if sc else b"", [])
        for _sc, ch, m in reader.iter_messages(log_time_order=False):
            out[ch.topic][4].append(bytes(m.data))
    return out


@pytest.mark.slow
def test_the_json_copy_carries_every_record_as_json_of_its_schema(
        mission_log: Path, tmp_path: Path) -> None:
    copy = tmp_path / "m.json.mcap"
    p = subprocess.run([*II, "log", "export", str(mission_log), str(copy)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "0 unconverted" in p.stdout
    src, out = _channels(mission_log), _channels(copy)
    assert set(out) == set(src)
    msgpack_topics = [t for t, c in src.items() if c[0] == "msgpack"]
    assert {t.split("/")[1] for t in msgpack_topics} == {"mission", "protocol"}
    for topic, (enc, name, schema_enc, schema, messages) in out.items():
        if topic not in msgpack_topics:  # the Foxglove and /plot channels: as they were
            assert (enc, name, schema, messages) == (src[topic][0], src[topic][1],
                                                     src[topic][3], src[topic][4]), topic
            continue
        assert enc == "json" and schema_enc == "jsonschema" and name, topic
        validator = jsonschema.Draft202012Validator(json.loads(schema))
        validator.check_schema(validator.schema)
        assert len(messages) == len(src[topic][4]) > 0, topic
        for data in messages:
            errors = [e.message for e in validator.iter_errors(json.loads(data))]
            assert not errors, (topic, errors[:3])
    a, b = load_mission(mission_log), load_mission(copy)
    assert (b.mission_id, b.config, b.steps, b.readings, b.result) == (
        a.mission_id, a.config, a.steps, a.readings, a.result)
    r = subprocess.run([*II, "replay", str(copy), "--quiet"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "OK: replay reproduces the log" in r.stdout, r.stdout


def test_a_message_that_is_not_json_of_its_schema_is_kept_unconverted(tmp_path: Path) -> None:
    log = tmp_path / "m.mcap"
    good = encode(MeasureRequest(request_id="r1", x=1.0, y=2.0, mission="abc123", seq=1,
                                 sender="ground/test", time=1.0))
    garbage = b"\xc1 not msgpack"
    bad_schema = encode(MeasureRequest(request_id="r2", x=1.0, y=2.0))[:-1] + b"\x00"
    with MissionLogWriter(log, fsync=False) as w:
        w.on_start(MissionConfig(mission_id="abc123").to_dict())
        for payload in (good, garbage, bad_schema):
            w.log_protocol("ground", "sent", "ii/sim/cmd/measure", payload)
    copy = tmp_path / "c.mcap"
    rep = export_json(log, copy)
    assert rep.unconverted == 2 and rep.converted["/protocol/ground/sent/ii/sim/cmd/measure"] == 1
    out = _channels(copy)
    kept = [json.loads(d) for d in out["/export/unconverted"][4]]
    assert [base64.b64decode(k["data_base64"]) for k in kept] == [garbage, bad_schema]
    assert kept[0]["error"].startswith("not msgpack") and "schema" in kept[1]["error"]
    validator = jsonschema.Draft202012Validator(json.loads(out["/export/unconverted"][3]))
    assert all(not list(validator.iter_errors(k)) for k in kept)
    assert json.loads(out["/protocol/ground/sent/ii/sim/cmd/measure"][4][0])["request_id"] == "r1"
