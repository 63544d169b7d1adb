"""Replay, report and resume from real mission logs (real missions, real processes, SIGKILL)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from ground.cli import main as ii
from ground.logs.codec import compare_records, pack, plain, unpack
from ground.logs.reader import load_mission, scan
from ground.logs.recover import recover
from ground.logs.replay import DECISION_KEYS, replay
from ground.logs.writer import MissionLogWriter
from ground.mission.config import MissionConfig
from ground.mission.loop import run_mission
from ground.mission.sources import SceneSource, simulated_scene
from ground.records import TOPIC_CONFIG, TOPIC_READING, TOPIC_RESULT, TOPIC_STEP
from ground.science.inquiry import InquiryConfig
from ground.science.models import Field, Levels
from ground.views.display import FoxgloveChannels
from sim.scene import Sensor

# small and fast, yet a real mission: nested sampling + entropy inquiry on a 2 cm grid
FAST = ["--inproc", "--n-live", "80", "--spacing", "2", "--max-measurements", "14",
        "--tolerance", "0.5"]


def seeded_mission(path: Path, seed: int = 4, max_measurements: int = 10):
    scene = simulated_scene("circle", [11.0, 16.0, 4.5], Levels(), Field())
    config = MissionConfig(model="circle", seed=seed, n_live=80, max_measurements=max_measurements,
                           inquiry=InquiryConfig(spacing_cm=2.0), mission_id=f"seed{seed}",
                           scene=scene.describe())
    w = MissionLogWriter(path, scene=scene.describe(), channels=[FoxgloveChannels()])
    result = run_mission(config, SceneSource(scene, seed=seed), observers=[w])
    return config, result


@pytest.fixture(scope="module")
def mission_log(tmp_path_factory: pytest.TempPathFactory):
    path = tmp_path_factory.mktemp("replay") / "seeded.mcap"
    config, result = seeded_mission(path)
    return path, config, result


def test_log_matches_mission_result(mission_log) -> None:
    path, config, result = mission_log
    log = load_mission(path)
    assert log.complete
    assert len(log.readings) == result.n_measurements
    for rec, m in zip(log.readings, result.measurements, strict=True):
        assert compare_records({k: v for k, v in rec.items() if k != "n"}, plain(m)) == []
    assert log.result["stop_reason"] == result.stop_reason
    assert MissionConfig.from_dict(log.config) == config


def test_replay_reproduces_decisions_exactly(mission_log) -> None:
    path, _, result = mission_log
    rep = replay(path)
    assert rep.ok, rep.describe()
    assert rep.steps_compared == result.n_measurements + 1
    assert not rep.stopped_early
    assert ii(["replay", str(path)]) == 0


def rewrite(src: Path, dst: Path, change) -> None:
    """Copy a log record by record; ``change(topic, obj)`` returns a mission record's new plain
    data (or None: keep its bytes)."""
    s = scan(src)
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        ids = {}
        for sid, sc in sorted(s.schemas.items()):
            ids[sid] = w.register_schema(sc.name, sc.encoding, sc.data)
        cids = {}
        for cid, ch in sorted(s.channels.items()):
            cids[cid] = w.register_channel(ch.topic, ch.message_encoding,
                                           ids.get(ch.schema_id, 0), dict(ch.metadata))
        for m in s.messages:
            data = m.data
            topic = s.channels[m.channel_id].topic
            if topic.startswith("/mission/"):
                new = change(topic, unpack(data))
                if new is not None:
                    data = pack(new)
            w.add_message(cids[m.channel_id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()


def tamper(src: Path, dst: Path, n: int, delta: float) -> None:
    """Copy a log, adding ``delta`` to the value of reading ``n``."""
    def change(topic: str, obj: dict) -> dict | None:
        if topic == TOPIC_READING and obj["n"] == n:
            return {**obj, "value": obj["value"] + delta}
        return None

    rewrite(src, dst, change)


def _old_scene(scene: dict | None) -> dict | None:
    if scene is None:
        return None
    return {"model" if k == "shape" else k: v for k, v in scene.items()}


def to_old_spelling(topic: str, obj: dict) -> dict | None:
    """A record as it would have been spelled before issue 11 (and a scene in the summary's
    spelling, which the reader accepts too)."""
    if topic == TOPIC_STEP:
        return {**obj, "models": {k: {"log_z": m["log_evidence"],
                                      "log_z_err": m["log_evidence_err"]}
                                  for k, m in obj["models"].items()}}
    if topic == TOPIC_CONFIG:
        return {**obj, "scene": _old_scene(obj["scene"]),
                "config": {**obj["config"], "scene": _old_scene(obj["config"]["scene"])}}
    if topic == TOPIC_RESULT:
        return {**obj, "config": {**obj["config"], "scene": _old_scene(obj["config"]["scene"])}}
    return None


@pytest.mark.slow
def test_a_log_in_old_spelling_replays_reports_and_reads(mission_log, tmp_path: Path,
                                                         capsys) -> None:
    """A log whose steps spell the evidence ``log_z`` (as before issue 11) replays without a
    divergence, and ``ii log info`` and ``ii report`` read it."""
    path, _, _ = mission_log
    old = tmp_path / "old.mcap"
    rewrite(path, old, to_old_spelling)
    s = scan(old)
    step = next(unpack(m.data) for m in s.messages if s.channels[m.channel_id].topic == TOPIC_STEP)
    assert "log_z" in step["models"]["circle"]  # really the old spelling on disk
    assert load_mission(old).steps == load_mission(path).steps
    assert load_mission(old).scene == load_mission(path).scene
    rep = replay(old)
    assert rep.ok, rep.describe()
    assert ii(["replay", str(old)]) == 0
    assert ii(["log", "info", str(old)]) == 0
    assert "scene: circle" in capsys.readouterr().out
    assert ii(["report", str(old), "--out", str(tmp_path / "report")]) == 0
    assert (tmp_path / "report" / "convergence.png").exists()


def test_replay_reports_divergence(mission_log, tmp_path: Path) -> None:
    path, _, _ = mission_log
    bad = tmp_path / "tampered.mcap"
    tamper(path, bad, n=2, delta=-1.0)  # reading 2 flips between white and black
    rep = replay(bad)
    assert not rep.ok
    assert rep.number_divergences  # posterior after reading 2 differs
    assert any(d.startswith("step n=2") for d in rep.number_divergences + rep.decision_divergences)
    assert ii(["replay", str(bad)]) == 1


def test_replay_of_truncated_log_stops_at_its_end(mission_log, tmp_path: Path) -> None:
    path, _, _ = mission_log
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    log = load_mission(cut)
    assert 0 < len(log.readings) < 10
    rep = replay(cut)
    assert rep.ok, rep.describe()
    assert rep.stopped_early and rep.steps_compared == len(log.readings) + (
        len(log.steps) > len(log.readings))


@pytest.mark.slow
def test_cli_info_and_report(mission_log, tmp_path: Path, capsys) -> None:
    path, _, result = mission_log
    assert ii(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and f"readings: {result.n_measurements}" in out
    assert "/display/entropy" in out and "foxglove.Grid" in out
    out_dir = tmp_path / "report"
    assert ii(["report", str(path), "--out", str(out_dir)]) == 0
    pngs = sorted(p.name for p in out_dir.glob("*.png"))
    assert "convergence.png" in pngs and any(p.startswith("figure2_step") for p in pngs)
    for p in out_dir.glob("*.png"):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_sigkill_real_mission_recover_and_resume(tmp_path: Path) -> None:
    """Kill a real ``ii mission --inproc`` process mid-mission; recover its log; nothing
    fsynced is lost; then resume the mission from the log (the ground restart) and get exactly
    the readings and decisions of an uninterrupted run with the same seed."""
    seed = 5
    whole = tmp_path / "whole.mcap"
    assert ii(["mission", "--seed", str(seed), "--quiet", "--log", str(whole), *FAST]) == 0
    ref = load_mission(whole)
    assert len(ref.readings) >= 6

    killed = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ground", "mission", "--seed", str(seed), "--log", str(killed),
         "--quiet", *FAST], stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    seen = 0
    try:
        deadline = time.monotonic() + 120
        while seen < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
            if killed.exists():
                try:  # read the file while it is being written
                    seen = len(load_mission(killed).readings)
                except ValueError:  # not even the MCAP magic yet
                    seen = 0
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "mission ended before it could be killed"
    log = load_mission(killed)
    assert not log.complete
    assert len(log.readings) >= seen  # everything fsynced before the kill is there
    assert len(log.readings) < len(ref.readings)
    for a, b in zip(log.readings, ref.readings, strict=False):
        assert compare_records(a, b) == []

    fixed = tmp_path / "fixed.mcap"
    rep = recover(killed, fixed)
    assert rep.readings == len(log.readings)
    with open(fixed, "rb") as f:
        n = sum(1 for _, ch, _ in make_reader(f).iter_messages() if ch.topic == TOPIC_READING)
    assert n == len(log.readings)

    # ground restart: resume the killed log in place
    writer, prior = MissionLogWriter.resume(killed, channels=[FoxgloveChannels()])
    config = MissionConfig.from_dict(prior.config)
    sc = prior.scene
    scene = simulated_scene(sc["shape"], list(sc["params"].values()),
                            Levels(**prior.config["levels"]), Field())
    source = SceneSource(Sensor(scene, seed=seed, start_index=len(prior.readings)))
    result = run_mission(config, source, observers=[writer], prior_readings=prior.readings)
    assert result.resume_divergences == []
    assert writer.resume_mismatches == []
    done = load_mission(killed)
    assert done.complete
    assert [compare_records(a, b) for a, b in zip(done.readings, ref.readings, strict=True)] == [
        []] * len(ref.readings)
    for a, b in zip(done.steps, ref.steps, strict=True):
        assert {k: a.get(k) for k in DECISION_KEYS} == {k: b.get(k) for k in DECISION_KEYS}
        assert np.array_equal(a["mean"], b["mean"])
    assert [e["kind"] for e in done.events] == ["resumed", "restart"]
    assert replay(killed).ok


def test_a_field_added_since_an_old_log_was_written_is_not_a_replay_difference() -> None:
    old = {"n": 3, "mean": [1.0, 2.0], "chosen": [1.0, 2.0]}
    new = {**old, "model_check": {"p_value": 0.5}, "calibration": False}
    assert compare_records(old, new, newer_b=True) == []
    assert sorted(compare_records(old, new)) == ["calibration: only in second",
                                                 "model_check: only in second"]
    # a field the old log has and the replay lacks is still a difference, and so is a value
    assert compare_records(new, old, newer_b=True) != []
    assert compare_records(old, {**new, "n": 4}, newer_b=True) == ["n: 3 != 4"]
