"""Whole missions with the real NXT driver (nxt-python's socket backend) over the emulated brick,
between real router, emulator, edge and ground processes over Zenoh on loopback.

The emulated motors run ten times faster than real time (``--speed 10``).  Faults are injected
through the emulator's control port while the mission runs: a lost reply, a disconnection, a
stalled motor and a low battery; each must reach the ground as a typed rejection (kept in the
mission log as a ``hardware_fault`` event), and the mission must go on to converge with every
reading taken exactly once.
"""

from __future__ import annotations

import json
import subprocess

import pytest
from runtimeutil import PYTHON, Proc, env, exactly_once, free_endpoint, ground_argv, processes

pytest.importorskip("nxt", reason="nxt-python (the nxt extra) is not installed")

from ground.logs.reader import load_mission  # noqa: E402
from sim.nxt.server import control  # noqa: E402

SPEED = "10"
SCENE = "circle:11,16,4.5"


def test_ii_mission_with_the_nxt_driver_over_the_emulator_converges(tmp_path):
    summary = tmp_path / "s.json"
    argv = [PYTHON, "-m", "ground", "mission", "--driver", "nxt-emulator", "--scene", SCENE,
            "--seed", "2", "--n-live", "120", "--summary", str(summary), "--no-log", "--quiet"]
    proc = subprocess.run(argv, env=env(II_NXT_EMULATOR_SPEED=SPEED), capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    s = json.loads(summary.read_text())
    assert s["converged"], s["stop_reason"]
    truth = {"x0": 11.0, "y0": 16.0, "r": 4.5}
    for name, p in s["estimate"]["params"].items():
        assert abs(p["mean"] - truth[name]) < 4 * p["sd"], (name, p)


def test_each_brick_fault_reaches_the_ground_typed_and_the_mission_resumes(tmp_path):
    endpoint = free_endpoint()
    zenoh = ["--mode", "client", "--connect", endpoint, "--connect-timeout", "-1"]
    with processes() as procs:
        router = Proc("router", [PYTHON, "-m", "ground.cli.router", "--listen", endpoint])
        procs.append(router)
        router.wait_for("router ready")
        emu = Proc("emulator", [PYTHON, "-m", "sim.nxt", "--port", "0", "--control-port", "0",
                                "--scene", SCENE, "--seed", "4", "--noise", "0.1",
                                "--speed", SPEED])
        procs.append(emu)
        ready = dict(w.split("=", 1) for w in emu.wait_for("nxt emulator ready").split()
                     if "=" in w)
        ctl = int(ready["control"])
        nxt = ["--driver", "nxt", "--nxt-server", f"127.0.0.1:{ready['port']}",
               "--driver-config", str(tmp_path / "nxt.json"), "--instrument", "sim"]
        cal = subprocess.run([PYTHON, "-m", "edge", *nxt, f"--reference-white={ready['white']}",
                              f"--reference-black={ready['black']}", "calibrate"], env=env(),
                             capture_output=True, text=True, timeout=120)
        assert cal.returncode == 0, cal.stderr[-2000:]
        assert "calibration written" in cal.stdout and "raw ADC" in cal.stdout
        edge = Proc("edge", [PYTHON, "-m", "edge", *zenoh, *nxt, "--journal",
                             str(tmp_path / "edge.journal"), "--log-level", "INFO"])
        procs.append(edge)
        edge.wait_for("edge ready")
        log = tmp_path / "m.mcap"
        ground = Proc("ground", ground_argv(endpoint, scene=SCENE, seed=4,
                                            extra=["--log", str(log), "--reading-timeout",
                                                   "120"]))
        procs.append(ground)

        def at(n: int, command: str) -> None:
            ground.wait_for(rf"\[\s*{n} readings\]", 120, stream="err")
            assert control(ctl, command)["ok"], command

        at(2, "timeout 1")
        at(4, "disconnect 1.5")
        at(6, "stall B 3")
        at(8, "battery 5600")
        edge.wait_for("low_battery", 60, stream="err")
        assert control(ctl, "battery 8200")["ok"]
        assert ground.wait(180) == 0, ground.tail()
        status = control(ctl, "status")
    mission = load_mission(log)
    assert mission.result is not None and mission.result["converged"]
    faults = [e for e in mission.events if e.get("kind") == "hardware_fault"]
    reasons = {e["reason"] for e in faults}
    assert {"brick_timeout", "brick_disconnected", "motor_stalled", "low_battery"} <= reasons
    ids = exactly_once(tmp_path / "edge.journal", log, mission.mission_id)
    assert len(ids) == len(mission.readings) >= 10
    assert status["dropped_replies"] == 1 and status["connections"] >= 3
