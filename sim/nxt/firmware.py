"""The emulated NXT brick: telegrams in, replies out, as the LEGO firmware (1.31) answers them.

Telegram layout (LEGO "Bluetooth Developer Kit", appendix 1 and 2): byte 0 is the command type
(``0x00`` direct command, ``0x01`` system command, ``| 0x80`` no reply wanted), byte 1 the
opcode, then the arguments, little endian.  A reply is ``0x02, opcode, status, ...``.  What is
answered, and how, follows the firmware's sources (``c_cmd.c`` ``cCmdHandleRemoteCommands`` for
direct commands, ``c_comm.c`` ``cCommInterpreteCmd`` for system commands):

* an unknown direct opcode is answered with status ``0xBE`` (``ERR_RC_UNKNOWN_CMD``) and no data;
* a bad port number with ``0xC0`` (``ERR_RC_ILLEGAL_VAL``) and the reply's data zeroed;
* a command type other than direct, system or reply is not answered at all;
* an unknown system opcode falls through the firmware's ``default`` branch: the reply is sent
  with the request's length and an undefined body; the emulator sends zeros there;
* with no program running, ``STOPPROGRAM``, ``GETCURRENTPROGRAMNAME`` and the mailbox commands
  answer ``0xEC`` (no active program); the low-speed (I2C) commands on a port that is not set up
  for it answer ``0xE0``; file commands find no file (``0x87``).

Output module (``c_output.c`` / ``d_output.c``): ``SETOUTPUTSTATE`` sets speed, mode, regulation,
run state and tacho limit.  A tacho limit is added to the motor's running target
(``MotorTachoCountToRun``: relative to the previous target, which follows the count while the
motor runs unlimited), and when the count passes it the run state becomes IDLE and the motor
floats (coasts) to a stop.  ``RUNNING`` with speed 0 and ``BRAKE`` holds the motor; speed
regulation makes the speed ``10 * power`` deg/s whatever the load, up to full power.
``GETOUTPUTSTATE`` reports the commanded fields, the run state, and the three counters: tacho
count (since the brick started), block tacho count and rotation count (reset by
``RESETMOTORPOSITION`` with relative true and false).  RAMPUP / RAMPDOWN are run as RUNNING and
synchronized regulation as speed regulation (simplifications).

Input module (``c_input.c``): ``SETINPUTMODE`` sets a port's type and mode and makes its data
invalid for 20 ms; the light sensor (``LIGHT_ACTIVE`` = floodlight on, ``LIGHT_INACTIVE`` =
off) gives the raw ADC value, the normalized value ``1023 - min(1023, (raw - 200) * 100 / 68)``
and the scaled value of the mode (RAW: normalized; PCTFULLSCALE: normalized * 100 / 1023;
BOOLEAN: thresholds 45 % / 55 %).  Ports with no sensor read raw 1023.

Times: simulated seconds.  The brick is not thread-safe by itself: the server serializes.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from sim.nxt.world import World

# command types
DIRECT = 0x00
SYSTEM = 0x01
REPLY = 0x02
NO_REPLY = 0x80

# status bytes (the firmware's error codes, as nxt.telegram.CODES lists them)
OK = 0x00
ERR_UNKNOWN_CMD = 0xBE
ERR_ILLEGAL_VAL = 0xC0
ERR_NO_PROG = 0xEC
ERR_CHANNEL_NOT_READY = 0xE0
ERR_FILE_NOT_FOUND = 0x87

# output modes, regulation modes, run states
MOTORON, BRAKE, REGULATED = 0x01, 0x02, 0x04
REG_IDLE, REG_SPEED, REG_SYNC = 0, 1, 2
RUN_IDLE, RUN_RAMPUP, RUN_RUNNING, RUN_RAMPDOWN = 0x00, 0x10, 0x20, 0x40

# sensor types and modes
NO_SENSOR, LIGHT_ACTIVE, LIGHT_INACTIVE = 0x00, 0x05, 0x06
MODE_RAW, MODE_BOOL, MODE_PCT = 0x00, 0x20, 0x80
MODEMASK = 0xE0

PROTOCOL_VERSION = (1, 124)
FIRMWARE_VERSION = (1, 31)
TICK_S = 0.001
"""The firmware's output module runs every millisecond."""
INVALID_S = 0.020
"""Input data is invalid for 20 ms after a type change (``INVALID_RELOAD_NORMAL``)."""

# argument bytes after the opcode, by opcode; None = variable (see _length)
DIRECT_ARGS: dict[int, int | None] = {
    0x00: 20, 0x01: 0, 0x02: 21, 0x03: 4, 0x04: 10, 0x05: 3, 0x06: 1, 0x07: 1, 0x08: 1,
    0x09: None, 0x0A: 2, 0x0B: 0, 0x0C: 0, 0x0D: 0, 0x0E: 1, 0x0F: None, 0x10: 1, 0x11: 0,
    0x13: 3,
}
SYSTEM_ARGS: dict[int, int] = {0x88: 0, 0x9B: 0, 0x98: 15, 0x86: 20, 0x80: 20, 0x9A: 0}


def _u32(v: int) -> bytes:
    return struct.pack("<I", v & 0xFFFFFFFF)


def _s32(v: int) -> bytes:
    return struct.pack("<i", max(-(2**31), min(2**31 - 1, int(v))))


def telegram_length(data: bytes) -> int | None:
    """Length of the telegram at the start of ``data``, if known from its opcode (bytes)."""
    if len(data) < 2:
        return None
    kind, op = data[0] & ~NO_REPLY, data[1]
    if kind == DIRECT:
        n = DIRECT_ARGS.get(op, -1)
        if n is None:
            if op == 0x09 and len(data) >= 4:  # MESSAGEWRITE: inbox, size, message
                return 4 + data[3]
            if op == 0x0F and len(data) >= 4:  # LSWRITE: port, tx length, rx length, data
                return 5 + data[3]
            return None
        return None if n < 0 else 2 + n
    if kind == SYSTEM:
        n = SYSTEM_ARGS.get(op)
        return None if n is None else 2 + n
    return None


@dataclass
class OutputPort:
    """One output port: the IO map fields as commanded and the output module's state."""

    power: int = 0
    mode: int = 0
    reg_mode: int = 0
    turn_ratio: int = 0
    run_state: int = RUN_IDLE
    tacho_limit: int = 0
    # d_output.c state
    state: int = RUN_IDLE
    set_speed: float = 0.0
    last_sign: int = 1
    run_forever: bool = True
    target: int = 0
    regulated: bool = False
    brake: bool = False
    actual: float = 0.0
    block0: int = 0
    rotation0: int = 0


@dataclass
class InputPort:
    """One input port: sensor type and mode, and when its data becomes valid (sim s)."""

    sensor_type: int = NO_SENSOR
    mode: int = MODE_RAW
    valid_from: float = 0.0
    scaled_offset: int = 0


def normalized_light(raw: int) -> int:
    """The firmware's normalized value of a light sensor's raw ADC value (``cInputCalcFullScale``
    with ``NEWLIGHTSENSORMIN`` = 200 and ``NEWLIGHTSENSORPCTDYN`` = 68, inverted)."""
    v = max(0, raw - 200) * 100 // 68
    return 1023 - min(1023, v)


class Brick:
    """The brick's firmware over a :class:`~sim.nxt.world.World`.

    :meth:`handle` takes one telegram and returns the reply bytes (or None: no reply);
    :meth:`advance` runs the output module and the motors up to a simulated time.
    """

    def __init__(self, world: World, *, name: str = "NXT",
                 address: bytes = b"\x00\x16\x53\x0a\x1b\x2c") -> None:
        self.world = world
        self.name = name
        self.address = address
        self.outputs = [OutputPort() for _ in range(3)]
        self.inputs = [InputPort() for _ in range(4)]
        self.t = 0.0
        self.telegrams = 0
        self.unknown = 0

    # ------------------------------------------------------------------ time

    def counts(self, port: int) -> int:
        """Tacho count of a port (whole degrees since the brick started)."""
        return int(round(self.world.motors[port].theta))

    def advance(self, t: float) -> None:
        """Run the firmware and the motors up to simulated time ``t`` (s), 1 ms ticks."""
        w = self.world
        while self.t + TICK_S <= t + 1e-12:
            if self._idle():
                self.t = t
                return
            w.update_loads()
            for i, out in enumerate(self.outputs):
                self._tick(i, out)
            self.t += TICK_S

    def _idle(self) -> bool:
        """Nothing moves and nothing is driven: time can jump."""
        for m, out in zip(self.world.motors, self.outputs, strict=True):
            if m.omega != 0.0:
                return False
            if out.state == RUN_RUNNING and (out.set_speed != 0 or out.actual != 0):
                return False
        return True

    def _tick(self, i: int, out: OutputPort) -> None:
        m = self.world.motors[i]
        count = self.counts(i)
        if out.state == RUN_RUNNING:
            if not out.run_forever:
                if (out.set_speed > 0 and count >= out.target) or (
                        out.set_speed < 0 and count <= out.target):
                    out.state = RUN_IDLE  # dOutputTachoLimitControl: limit reached
                    out.regulated = False
            elif out.set_speed != 0:
                out.target = count
        volts = self.world.battery_mv
        if out.state == RUN_RUNNING:
            if out.regulated:
                out.actual = m.regulated_power(10.0 * out.set_speed, volts)
            else:
                out.actual = out.set_speed
            if out.actual == 0 and out.set_speed == 0:
                mode = "brake" if out.brake else "coast"
            else:
                mode = "drive"
        else:  # dOutputMotorIdleControl: float, speeds decay by one unit per ms
            out.actual = 0.0
            if out.set_speed:
                out.set_speed -= 1 if out.set_speed > 0 else -1
            mode = "coast"
        m.step(TICK_S, self.t, out.actual, mode, volts)

    # ------------------------------------------------------------------ telegrams

    def handle(self, data: bytes) -> bytes | None:
        """Execute one telegram; the reply (``0x02, opcode, status, ...``) or None."""
        self.telegrams += 1
        if len(data) < 2:
            return None
        kind, op = data[0], data[1]
        reply_wanted = not kind & NO_REPLY
        kind &= ~NO_REPLY
        if kind == DIRECT:
            status, body = self._direct(op, data[2:])
        elif kind == SYSTEM:
            status, body = self._system(op, data[2:], len(data))
        else:  # reply telegrams and unknown types: never answered
            return None
        if not reply_wanted:
            return None
        return bytes((REPLY, op, status)) + body

    def _direct(self, op: int, a: bytes) -> tuple[int, bytes]:
        need = DIRECT_ARGS.get(op, -1)
        if need == -1:
            self.unknown += 1
            return ERR_UNKNOWN_CMD, b""
        if need is not None and len(a) < need:
            return ERR_ILLEGAL_VAL, b""
        if op == 0x04:  # SETOUTPUTSTATE
            port = a[0]
            if port >= 3 and port != 0xFF:
                return ERR_ILLEGAL_VAL, b""
            power, mode, reg, turn, run = struct.unpack("<bBBbB", a[1:6])
            (limit,) = struct.unpack("<I", a[6:10])
            for p in range(3) if port == 0xFF else (port,):
                self._set_output(self.outputs[p], power, mode, reg, turn, run, limit)
            return OK, b""
        if op == 0x06:  # GETOUTPUTSTATE
            port = a[0]
            if port >= 3:
                return ERR_ILLEGAL_VAL, bytes(22)
            out = self.outputs[port]
            count = self.counts(port)
            run_state = out.state if out.state in (RUN_IDLE, RUN_RUNNING) else RUN_RUNNING
            body = struct.pack("<BbBBbB", port, out.power, out.mode, out.reg_mode,
                               out.turn_ratio, run_state)
            body += _u32(out.tacho_limit) + _s32(count) + _s32(count - out.block0)
            body += _s32(count - out.rotation0)
            return OK, body
        if op == 0x0A:  # RESETMOTORPOSITION
            port, relative = a[0], a[1]
            if port >= 3:
                return ERR_ILLEGAL_VAL, b""
            if relative:
                self.outputs[port].block0 = self.counts(port)
            else:
                self.outputs[port].rotation0 = self.counts(port)
            return OK, b""
        if op == 0x05:  # SETINPUTMODE
            port = a[0]
            if port >= 4:
                return ERR_ILLEGAL_VAL, b""
            inp = self.inputs[port]
            inp.sensor_type, inp.mode = a[1], a[2]
            inp.valid_from = self.t + INVALID_S
            return OK, b""
        if op == 0x07:  # GETINPUTVALUES
            port = a[0]
            if port >= 4:
                return ERR_ILLEGAL_VAL, bytes(13)
            return OK, self._input_values(port)
        if op == 0x08:  # RESETINPUTSCALEDVALUE
            if a[0] >= 4:
                return ERR_ILLEGAL_VAL, b""
            return OK, b""
        if op == 0x0B:  # GETBATTERYLEVEL
            return OK, struct.pack("<H", int(self.world.battery_mv))
        if op == 0x0D:  # KEEPALIVE: sleep timeout 10 min, in ms
            return OK, _u32(10 * 60 * 1000)
        if op in (0x03, 0x0C):  # PLAYTONE, STOPSOUNDPLAYBACK
            return OK, b""
        if op in (0x00, 0x02):  # STARTPROGRAM, PLAYSOUNDFILE: no such file
            return ERR_ILLEGAL_VAL, b""
        if op == 0x01:  # STOPPROGRAM
            return ERR_NO_PROG, b""
        if op == 0x11:  # GETCURRENTPROGRAMNAME
            return ERR_NO_PROG, bytes(20)
        if op == 0x09:  # MESSAGEWRITE
            return ERR_NO_PROG, b""
        if op == 0x13:  # MESSAGEREAD: local inbox, size 0, 59 bytes
            return ERR_NO_PROG, bytes((a[1], 0)) + bytes(59)
        if op in (0x0E, 0x0F, 0x10):  # LSGETSTATUS, LSWRITE, LSREAD
            if a[0] >= 4:
                return ERR_ILLEGAL_VAL, b""
            body = {0x0E: bytes(1), 0x0F: b"", 0x10: bytes(17)}[op]
            return ERR_CHANNEL_NOT_READY, body
        self.unknown += 1  # pragma: no cover - every listed opcode is handled above
        return ERR_UNKNOWN_CMD, b""

    def _set_output(self, out: OutputPort, power: int, mode: int, reg: int, turn: int,
                    run: int, limit: int) -> None:
        """c_output.c's update of one port: speed, then tacho limit, then mode."""
        out.power, out.mode, out.reg_mode, out.turn_ratio = power, mode, reg, turn
        out.run_state, out.tacho_limit = run, limit
        if mode & MOTORON:
            if run == RUN_IDLE:
                out.state = RUN_IDLE
                out.regulated = False
            else:  # RUNNING (RAMPUP / RAMPDOWN run as RUNNING)
                if power:
                    out.last_sign = 1 if power > 0 else -1
                out.set_speed = float(power)
                out.state = RUN_RUNNING
        if limit == 0:
            out.run_forever = True
        else:
            out.run_forever = False
            sign = (1 if out.set_speed > 0 else -1) if out.set_speed else out.last_sign
            out.target += sign * int(limit)
        out.brake = bool(mode & BRAKE)
        if mode & MOTORON:
            out.regulated = bool(mode & REGULATED) and reg in (REG_SPEED, REG_SYNC)
        else:
            out.set_speed = 0.0
            out.state = RUN_IDLE
            out.regulated = False

    def _input_values(self, port: int) -> bytes:
        inp = self.inputs[port]
        valid = self.t >= inp.valid_from
        light = inp.sensor_type in (LIGHT_ACTIVE, LIGHT_INACTIVE)
        if port == 0 and light:
            raw = self.world.raw_light(flood=inp.sensor_type == LIGHT_ACTIVE)
            norm = normalized_light(raw)
        else:
            raw, norm = 1023, 0 if light else 1023
        kind = inp.mode & MODEMASK
        if kind == MODE_PCT:
            scaled = norm * 100 // 1023
        elif kind == MODE_BOOL:
            scaled = 1 if norm > 1023 * 55 // 100 else 0
        else:
            scaled = norm
        return struct.pack("<B??BBHHhh", port, valid, False, inp.sensor_type, inp.mode, raw,
                           norm, scaled, norm)

    def _system(self, op: int, a: bytes, length: int) -> tuple[int, bytes]:
        if op == 0x88:  # GETFIRMWAREVERSION: protocol minor, major, firmware minor, major
            return OK, bytes((PROTOCOL_VERSION[1], PROTOCOL_VERSION[0],
                              FIRMWARE_VERSION[1], FIRMWARE_VERSION[0]))
        if op == 0x9B:  # GETDEVICEINFO: name[15], address[7], signal[4], free flash u32
            name = self.name.encode("ascii")[:14].ljust(15, b"\0")
            return OK, name + self.address + b"\0" + bytes(4) + _u32(64 * 1024)
        if op == 0x9A:  # BTGETADR
            return OK, self.address + b"\0"
        if op == 0x98:  # SETBRICKNAME
            self.name = a[:15].split(b"\0")[0].decode("ascii", "replace")
            return OK, b""
        if op in (0x86, 0x80):  # FINDFIRST, OPENREAD: no file on this brick
            return ERR_FILE_NOT_FOUND, bytes(25 if op == 0x86 else 5)
        self.unknown += 1
        return OK, bytes(max(0, length - 3))
