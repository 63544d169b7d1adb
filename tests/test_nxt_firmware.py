"""The emulated NXT brick's firmware, telegram by telegram, parsed by nxt-python's own code.

No sockets here: :meth:`sim.nxt.firmware.Brick.handle` takes the bytes nxt-python builds and
its replies are parsed by ``nxt.telegram.Telegram`` (status byte checks included), so a wrong
length, field or status would fail the library's parser, as it would against a real brick.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

pytest.importorskip("nxt", reason="nxt-python (the nxt extra) is not installed")
import nxt.error  # noqa: E402
from nxt.telegram import Opcode, Telegram  # noqa: E402

from protocol.kinematics import ArmConfig, Kinematics, load_arm_config  # noqa: E402
from sim.nxt.firmware import Brick, normalized_light, telegram_length  # noqa: E402
from sim.nxt.world import World  # noqa: E402
from sim.scene import CircleShape, Scene  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def brick() -> Brick:
    return Brick(World(scene=Scene(CircleShape(12.0, 17.0, 4.0)), seed=3))


def ask(b: Brick, tgram: Telegram) -> Telegram:
    raw = tgram.to_bytes()
    assert telegram_length(raw) in (None, len(raw))
    reply = b.handle(raw)
    assert reply is not None, "a telegram that wants a reply got none"
    out = Telegram(opcode=tgram.opcode, pkt=reply)
    out.check_status()
    return out


def set_output(b: Brick, port: int, power: int, mode: int, limit: int, reg: int = 1,
               run: int = 0x20) -> None:
    """SETOUTPUTSTATE, laid out as ``nxt.brick.Brick.set_output_state`` sends it."""
    raw = bytes((0x80, 0x04, port)) + struct.pack("<bBBbBI", power, mode, reg, 0, run, limit)
    assert telegram_length(raw) == len(raw) == 12
    assert b.handle(raw) is None  # no reply asked for


def test_device_info_and_firmware_version_parse_as_nxt_python_reads_them():
    b = brick()
    r = ask(b, Telegram(Opcode.SYSTEM_VERSIONS))
    prot = (r.parse_u8(), r.parse_u8())
    fw = (r.parse_u8(), r.parse_u8())
    assert prot == (124, 1) and fw == (31, 1)
    r = ask(b, Telegram(Opcode.SYSTEM_DEVICEINFO))
    assert r.parse_string(15) == "NXT"
    addr = [r.parse_u8() for _ in range(7)]
    assert addr[:3] == [0x00, 0x16, 0x53] and addr[6] == 0
    [r.parse_u8() for _ in range(4)]
    assert r.parse_u32() > 0
    r = ask(b, Telegram(Opcode.DIRECT_GET_BATT_LVL))
    assert r.parse_u16() == 8200
    r = ask(b, Telegram(Opcode.DIRECT_KEEP_ALIVE))
    assert r.parse_u32() == 600000


def test_an_unknown_direct_opcode_is_refused_with_the_firmware_status():
    b = brick()
    raw = bytes((0x00, 0x1F, 1, 2, 3))  # SETPROPERTY: not in the standard firmware
    reply = b.handle(raw)
    assert reply == bytes((0x02, 0x1F, 0xBE))
    with pytest.raises(nxt.error.DirectProtocolError, match="unknown command opcode"):
        Telegram(opcode=Opcode.DIRECT_SET_PROPERTY, pkt=reply).check_status()
    assert b.unknown == 1


def test_a_bad_port_gets_illegal_value_and_zeroed_data_and_odd_types_no_answer():
    b = brick()
    t = Telegram(Opcode.DIRECT_GET_OUT_STATE)
    t.add_u8(5)
    reply = b.handle(t.to_bytes())
    assert reply[:3] == bytes((0x02, 0x06, 0xC0)) and reply[3:] == bytes(22)
    with pytest.raises(nxt.error.DirectProtocolError, match="out-of-range"):
        Telegram(opcode=Opcode.DIRECT_GET_OUT_STATE, pkt=reply).check_status()
    assert b.handle(bytes((0x05, 0x06, 0))) is None  # no such command type: no reply
    assert b.handle(bytes((0x02, 0x06, 0))) is None  # replies are never answered
    with pytest.raises(nxt.error.NoActiveProgramError):
        ask(b, Telegram(Opcode.DIRECT_STOP_PROGRAM))


def test_the_light_sensor_reads_white_and_black_with_the_firmware_normalization():
    assert normalized_light(200) == 1023 and normalized_light(900) == 0
    assert normalized_light(504) == 1023 - (304 * 100 // 68)
    b = brick()
    t = Telegram(Opcode.DIRECT_SET_IN_MODE, reply_req=False)
    t.add_u8(0), t.add_u8(0x05), t.add_u8(0x00)  # S1: LIGHT_ACTIVE, RAW
    assert b.handle(t.to_bytes()) is None

    def values() -> tuple[bool, int, int, int]:
        q = Telegram(Opcode.DIRECT_GET_IN_VALS)
        q.add_u8(0)
        r = ask(b, q)
        r.parse_u8()
        valid = r.parse_bool()
        r.parse_bool(), r.parse_u8(), r.parse_u8()
        return valid, r.parse_u16(), r.parse_u16(), r.parse_s16()

    assert values()[0] is False  # invalid for 20 ms after the type change
    b.advance(0.05)
    valid, raw, norm, scaled = values()
    assert valid and norm == scaled == normalized_light(raw)
    assert 690 < raw < 740  # the arm's home pose is over black (off the field)
    q = b.world.kinematics.inverse(12.0, 17.0)
    g = b.world.geometry
    for m, qi, h, r in zip(b.world.motors, q, g.home, g.gear_ratios, strict=True):
        m.theta = (qi - h) * r
    _, raw_w, norm_w, _ = values()
    assert 480 < raw_w < 530 and norm_w > norm + 250


def test_a_tacho_limit_counts_from_the_running_target_and_the_motor_coasts_past_it():
    b = brick()
    set_output(b, 0, 60, 0x07, 360)  # ON | BRAKE | REGULATED, speed regulation, 360 degrees
    b.advance(3.0)
    first = b.counts(0)
    assert b.outputs[0].state == 0x00  # IDLE once the limit was passed
    assert 360 < first < 420  # it coasted on from about 600 deg/s
    set_output(b, 0, 60, 0x07, 360)  # the next limit adds to the target (720), not the count
    b.advance(6.0)
    coast = first - 360
    # the limit was at 720, so it stops a coast past 720, not a coast past first + 360
    assert abs(b.counts(0) - (720 + coast)) <= 5 < abs(b.counts(0) - (first + 360 + coast))


def test_speed_follows_power_battery_and_load_and_braking_stops_sooner_than_coasting():
    def speed(power: int, mv: float = 8200, port: int = 0, reg: int = 0, mode: int = 0x01,
              ) -> float:
        b = brick()
        b.world.battery_mv = mv
        set_output(b, port, power, mode, 0, reg=reg)
        b.advance(0.5)
        c0 = b.counts(port)
        b.advance(1.0)
        return float(b.counts(port) - c0) / 0.5

    assert speed(80) > 1.5 * speed(40) > 0
    assert speed(80, mv=6000) < 0.85 * speed(80)
    up, down = speed(60, port=1), -speed(-60, port=1)  # the elbow lifts the links
    assert up < down
    regulated = speed(40, mv=6500, reg=1, mode=0x05)
    assert abs(regulated - 400) < 20  # speed regulation: 10 deg/s per unit, whatever the load

    def stop_distance(brake: bool) -> int:
        b = brick()
        set_output(b, 0, 80, 0x01, 0, reg=0)
        b.advance(1.0)
        c0 = b.counts(0)
        if brake:
            set_output(b, 0, 0, 0x07, 0)  # what nxt-python's Motor.brake sends
        else:
            set_output(b, 0, 0, 0x00, 0, reg=0, run=0x00)  # Motor.idle
        b.advance(3.0)
        return b.counts(0) - c0

    assert 0 < stop_distance(True) < stop_distance(False) / 3


def test_the_shipped_arm_config_loads_and_bad_ones_say_what_is_wrong(tmp_path):
    cfg = load_arm_config(REPO / "deploy" / "nxt-arm.json")
    assert set(cfg.references) == {"white", "black"}
    assert cfg.geometry == ArmConfig().geometry  # the example is the default arm, written out
    for x, y in cfg.references.values():
        Kinematics(cfg.geometry).inverse(x, y)  # reachable
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"l1": 18, "l3": 2}))
    with pytest.raises(ValueError, match="bad.json.*unknown geometry key.*l3"):
        load_arm_config(bad)
    bad.write_text(json.dumps({"reference_patches": {"white": [1]}}))
    with pytest.raises(ValueError, match="reference patch 'white'"):
        load_arm_config(bad)
