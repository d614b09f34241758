"""LX-15D bus-servo emulator: the arm's five servos on one half-duplex UART, on a real pty.

Owns the LX bus protocol as the servos speak it (shared/reference/devices.md §1–§2), the servo
model behind it, and the joint mapping between servo units and the MuJoCo arm (``JointMap``, a
contract with the Rust daemon). The daemon's codec is tested against this file, so it follows the
vendor document and its test vectors, not any one library (devices.md lists their bugs).

Layers:

* ``ServoBus`` — sans-IO: ``feed(data, now_s)`` takes host bytes and returns ``[(t_write, bytes)]``
  replies due at ``now_s + reply_latency_ms``. Resyncs on ``55 55``; drops frames with a bad
  checksum, a Length outside 3..7, or a Length wrong for their command, and unknown commands; a
  half frame older than ``STALE_FRAME_S`` is discarded. Every drop is counted in ``stats``.
  Broadcast (0xFE): every servo acts, none replies, except to ID_READ.
* ``Servo`` — one servo: position setpoint in units (0–1000 ↔ 0–240°, 500 centre); MOVE_TIME_WRITE
  interpolates linearly from the current setpoint over ``time_ms``, no faster than
  ``max_speed_dps`` (default 375°/s = 0.16 s/60°, the from-memory LX-15D figure, devices.md §2);
  angle limits clamp the command; the angle offset is added to the command and subtracted from the
  reading; motor mode (speed −1000..1000); load/unload; voltage/temperature with their limits.
* ``ArmServos`` — servos 1–5 of the arm and ``JointMap``: measured joints in, joint targets out.
* ``PtyServoBus`` — the thread shell on a pty (``pty_link.PtyLink``), with the single-wire echo.
* ``python -m aerograsp_sitl.servo_bus --link PATH`` — the five servos standalone, joints following
  their setpoints with a first-order lag (no physics), for bring-up of the daemon's codec.

Assumptions (devices.md has no vendor figure for them):

* A move command (MOVE_TIME_WRITE, MOVE_START with a preset, OR_MOTOR_MODE_WRITE in motor mode)
  loads an unloaded servo, as LX servos do in practice (every public library moves servos without
  a LOAD first). Power-on is unloaded (the doc's default 0).
* LOAD after an unload holds the servo where it is measured, not where it was last told.
* Position commands in motor mode are ignored; back in servo mode the servo holds where it is.
  MOVE_STOP in motor mode sets the speed to 0.
* A servo outside its VIN or temperature limit unloads itself (the doc: "LED alarm and motor
  unloaded").
* LED_ERROR_READ returns the configured mask (default 7: all three faults flash the LED), not
  live faults (devices.md notes that is unconfirmed).
* Several servos answering one frame (ID_READ to 0xFE with more than one servo, or two servos
  sharing an id) would collide on a real wire; here the replies go out one after the other and
  ``stats["collisions"]`` counts them.
* A "silent" servo (fault injection) hears nothing and says nothing: a broken signal wire. It
  keeps holding its last command.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

from .pty_link import PtyLink

HEADER = b"\x55\x55"
BROADCAST_ID = 0xFE
UNIT_DEG = 0.24
UNIT_RAD = math.radians(UNIT_DEG)
CENTRE_UNITS = 500
STALE_FRAME_S = 0.05  # a half frame this old belongs to a request the host gave up on

MOVE_TIME_WRITE = 1
MOVE_TIME_READ = 2
MOVE_TIME_WAIT_WRITE = 7
MOVE_TIME_WAIT_READ = 8
MOVE_START = 11
MOVE_STOP = 12
ID_WRITE = 13
ID_READ = 14
ANGLE_OFFSET_ADJUST = 17
ANGLE_OFFSET_WRITE = 18
ANGLE_OFFSET_READ = 19
ANGLE_LIMIT_WRITE = 20
ANGLE_LIMIT_READ = 21
VIN_LIMIT_WRITE = 22
VIN_LIMIT_READ = 23
TEMP_MAX_LIMIT_WRITE = 24
TEMP_MAX_LIMIT_READ = 25
TEMP_READ = 26
VIN_READ = 27
POS_READ = 28
OR_MOTOR_MODE_WRITE = 29
OR_MOTOR_MODE_READ = 30
LOAD_OR_UNLOAD_WRITE = 31
LOAD_OR_UNLOAD_READ = 32
LED_CTRL_WRITE = 33
LED_CTRL_READ = 34
LED_ERROR_WRITE = 35
LED_ERROR_READ = 36

# the Length byte of each request (devices.md §1 command table); anything else is dropped
REQUEST_LENGTH = {
    MOVE_TIME_WRITE: 7, MOVE_TIME_READ: 3, MOVE_TIME_WAIT_WRITE: 7, MOVE_TIME_WAIT_READ: 3,
    MOVE_START: 3, MOVE_STOP: 3, ID_WRITE: 4, ID_READ: 3, ANGLE_OFFSET_ADJUST: 4,
    ANGLE_OFFSET_WRITE: 3, ANGLE_OFFSET_READ: 3, ANGLE_LIMIT_WRITE: 7, ANGLE_LIMIT_READ: 3,
    VIN_LIMIT_WRITE: 7, VIN_LIMIT_READ: 3, TEMP_MAX_LIMIT_WRITE: 4, TEMP_MAX_LIMIT_READ: 3,
    TEMP_READ: 3, VIN_READ: 3, POS_READ: 3, OR_MOTOR_MODE_WRITE: 7, OR_MOTOR_MODE_READ: 3,
    LOAD_OR_UNLOAD_WRITE: 4, LOAD_OR_UNLOAD_READ: 3, LED_CTRL_WRITE: 4, LED_CTRL_READ: 3,
    LED_ERROR_WRITE: 4, LED_ERROR_READ: 3,
}
MIN_LENGTH, MAX_LENGTH = 3, 7

ERR_OVER_TEMPERATURE, ERR_OVER_VOLTAGE, ERR_LOCKED_ROTOR = 1, 2, 4


def checksum(body: bytes) -> int:
    """~(ID + Length + Cmd + params) & 0xFF, over everything after the header."""
    return (~sum(body)) & 0xFF


def frame(servo_id: int, cmd: int, params: bytes = b"") -> bytes:
    """One LX frame: 55 55 ID Length Cmd params Checksum (Length = len(params) + 3)."""
    body = bytes((servo_id & 0xFF, len(params) + 3, cmd & 0xFF)) + bytes(params)
    return HEADER + body + bytes((checksum(body),))


def u16(v: int) -> bytes:
    return int(v & 0xFFFF).to_bytes(2, "little")


def i16(v: int) -> bytes:
    v = max(-32768, min(32767, int(v)))
    return (v & 0xFFFF).to_bytes(2, "little")


def _s16(b: bytes) -> int:
    return int.from_bytes(b, "little", signed=True)


def _u16(b: bytes) -> int:
    return int.from_bytes(b, "little")


def _s8(b: int) -> int:
    return b - 256 if b > 127 else b


# ---------------------------------------------------------------------------------------------
class Servo:
    """One LX-15D. Units throughout; ``_sp_units`` is in the host's (commanded) units, the
    physical units that drive the joint are that plus the angle offset."""

    def __init__(self, servo_id: int, start_units: float = CENTRE_UNITS, max_speed_dps: float = 375.0,
                 vin_mv: int = 7400, temp_c: int = 35, name: str = ""):
        if not 0 <= servo_id <= 253:
            raise ValueError(f"servo id must be 0..253, got {servo_id}")
        if not max_speed_dps > 0:
            raise ValueError(f"servo max_speed_dps must be > 0, got {max_speed_dps}")
        self.id = servo_id
        self.name = name
        self.max_speed_units_s = max_speed_dps / UNIT_DEG
        self.vin_mv = int(vin_mv)
        self.temp_c = int(temp_c)
        self.silent = False
        # the physical reading the world gives (units, offset not applied); None = an ideal servo
        self.measured_units: Optional[float] = None
        self.loaded = False
        self.motor_mode = False
        self.motor_speed = 0
        self.offset_units = 0
        self.saved_offset_units = 0
        self.limit_units = (0, 1000)
        self.vin_limit_mv = (4500, 12000)
        self.temp_max_c = 85
        self.led_off = 0
        self.led_error_mask = ERR_OVER_TEMPERATURE | ERR_OVER_VOLTAGE | ERR_LOCKED_ROTOR
        self.faults = 0
        # trajectory in commanded units: from -> to over [t0, t0 + dur]
        self._from_units = float(start_units)
        self._to_units = float(start_units)
        self._t0_s = 0.0
        self._dur_s = 0.0
        self._sp_units = float(start_units)
        self.last_move = (int(round(start_units)), 0)  # MOVE_TIME_READ: (pos, time_ms)
        self.preset: Optional[tuple[int, int]] = None  # MOVE_TIME_WAIT_WRITE
        self.moves = 0

    # ---- motion --------------------------------------------------------------------------
    def setpoint_at(self, t_s: float) -> float:
        if self._dur_s <= 0.0 or t_s >= self._t0_s + self._dur_s:
            return self._to_units
        f = (t_s - self._t0_s) / self._dur_s
        if f <= 0.0:
            return self._from_units
        return self._from_units + (self._to_units - self._from_units) * f

    def update(self, t_s: float) -> None:
        self._sp_units = self.setpoint_at(t_s)

    def target(self) -> Optional[float]:
        """The physical units the joint is driven to, or None when it is not driven (unloaded,
        or in motor mode, where a position does not apply)."""
        if not self.loaded or self.motor_mode:
            return None
        return self._sp_units + self.offset_units

    def _hold(self, units: float) -> None:
        self._from_units = self._to_units = self._sp_units = float(units)
        self._dur_s = 0.0

    def _hold_here(self, t_s: float) -> None:
        if self.measured_units is not None:
            self._hold(self.measured_units - self.offset_units)
        else:
            self._hold(self.setpoint_at(t_s))

    def move(self, pos_units: int, time_ms: int, t_s: float) -> None:
        if self.motor_mode:
            return
        lo, hi = self.limit_units
        target = float(min(max(pos_units, lo), hi))
        time_ms = min(max(int(time_ms), 0), 30000)
        if not self.loaded:
            self._set_loaded(True, t_s)
        start = self.setpoint_at(t_s)
        dur = max(time_ms / 1000.0, abs(target - start) / self.max_speed_units_s)
        self._from_units, self._to_units, self._t0_s, self._dur_s = start, target, t_s, dur
        self.last_move = (int(target), time_ms)
        self.moves += 1

    def _set_loaded(self, on: bool, t_s: float) -> None:
        if on and self.faults:
            return  # a servo in alarm stays unloaded
        if on and not self.loaded:
            self._hold_here(t_s)
        self.loaded = on

    def _check_faults(self, t_s: float) -> None:
        f = 0
        if not self.vin_limit_mv[0] <= self.vin_mv <= self.vin_limit_mv[1]:
            f |= ERR_OVER_VOLTAGE
        if self.temp_c > self.temp_max_c:
            f |= ERR_OVER_TEMPERATURE
        self.faults = f
        if f:
            self.loaded = False

    def set_vin_mv(self, mv: int, t_s: float = 0.0) -> None:
        self.vin_mv = int(mv)
        self._check_faults(t_s)

    def set_temp_c(self, c: int, t_s: float = 0.0) -> None:
        self.temp_c = int(c)
        self._check_faults(t_s)

    def reported_units(self, t_s: float) -> int:
        """POS_READ: the measured position, quantised to a unit, offset removed; may be < 0."""
        phys = self.measured_units if self.measured_units is not None else self.setpoint_at(t_s) + self.offset_units
        return int(math.floor(phys + 0.5)) - self.offset_units

    # ---- protocol ------------------------------------------------------------------------
    def handle(self, cmd: int, p: bytes, t_s: float):
        """Act on one request (its length already checked): the reply's parameters (bytes), None
        for a write, or False for a bad parameter (ignored; the bus counts it)."""
        if cmd == MOVE_TIME_WRITE:
            self.move(_u16(p[0:2]), _u16(p[2:4]), t_s)
        elif cmd == MOVE_TIME_READ:
            return u16(self.last_move[0]) + u16(self.last_move[1])
        elif cmd == MOVE_TIME_WAIT_WRITE:
            self.preset = (min(_u16(p[0:2]), 1000), min(_u16(p[2:4]), 30000))
        elif cmd == MOVE_TIME_WAIT_READ:
            pos, ms = self.preset if self.preset is not None else self.last_move
            return u16(pos) + u16(ms)
        elif cmd == MOVE_START:
            if self.preset is not None:
                self.move(self.preset[0], self.preset[1], t_s)
        elif cmd == MOVE_STOP:
            if self.motor_mode:
                self.motor_speed = 0
            else:
                self._hold(self.setpoint_at(t_s))
        elif cmd == ID_WRITE:
            if p[0] > 253:
                return False
            self.id = p[0]
        elif cmd == ID_READ:
            return bytes((self.id,))
        elif cmd == ANGLE_OFFSET_ADJUST:
            off = _s8(p[0])
            if not -125 <= off <= 125:
                return False
            # the servo jumps by the change: the setpoint stays in commanded units
            self.offset_units = off
        elif cmd == ANGLE_OFFSET_WRITE:
            self.saved_offset_units = self.offset_units
        elif cmd == ANGLE_OFFSET_READ:
            return bytes((self.offset_units & 0xFF,))
        elif cmd == ANGLE_LIMIT_WRITE:
            lo, hi = _u16(p[0:2]), _u16(p[2:4])
            if not (lo < hi <= 1000):
                return False
            self.limit_units = (lo, hi)
        elif cmd == ANGLE_LIMIT_READ:
            return u16(self.limit_units[0]) + u16(self.limit_units[1])
        elif cmd == VIN_LIMIT_WRITE:
            lo, hi = _u16(p[0:2]), _u16(p[2:4])
            if not (4500 <= lo < hi <= 12000):
                return False
            self.vin_limit_mv = (lo, hi)
            self._check_faults(t_s)
        elif cmd == VIN_LIMIT_READ:
            return u16(self.vin_limit_mv[0]) + u16(self.vin_limit_mv[1])
        elif cmd == TEMP_MAX_LIMIT_WRITE:
            if not 50 <= p[0] <= 100:
                return False
            self.temp_max_c = p[0]
            self._check_faults(t_s)
        elif cmd == TEMP_MAX_LIMIT_READ:
            return bytes((self.temp_max_c,))
        elif cmd == TEMP_READ:
            return bytes((max(0, min(255, self.temp_c)),))
        elif cmd == VIN_READ:
            return u16(self.vin_mv)
        elif cmd == POS_READ:
            return i16(self.reported_units(t_s))
        elif cmd == OR_MOTOR_MODE_WRITE:
            mode, speed = p[0], _s16(p[2:4])
            if mode not in (0, 1) or not -1000 <= speed <= 1000:
                return False
            if mode == 1:
                self.motor_mode = True
                self.motor_speed = speed
                if not self.loaded:
                    self._set_loaded(True, t_s)
            else:
                if self.motor_mode:
                    self._hold_here(t_s)
                self.motor_mode = False
                self.motor_speed = 0
        elif cmd == OR_MOTOR_MODE_READ:
            return bytes((1 if self.motor_mode else 0, 0)) + i16(self.motor_speed if self.motor_mode else 0)
        elif cmd == LOAD_OR_UNLOAD_WRITE:
            if p[0] not in (0, 1):
                return False
            self._set_loaded(p[0] == 1, t_s)
        elif cmd == LOAD_OR_UNLOAD_READ:
            return bytes((1 if self.loaded else 0,))
        elif cmd == LED_CTRL_WRITE:
            if p[0] not in (0, 1):
                return False
            self.led_off = p[0]
        elif cmd == LED_CTRL_READ:
            return bytes((self.led_off,))
        elif cmd == LED_ERROR_WRITE:
            if p[0] > 7:
                return False
            self.led_error_mask = p[0]
        elif cmd == LED_ERROR_READ:
            return bytes((self.led_error_mask,))
        return None


# ---------------------------------------------------------------------------------------------
def _new_stats() -> dict:
    return {"rx_bytes": 0, "frames": 0, "garbage_bytes": 0, "bad_checksum": 0, "bad_length": 0,
            "unknown_cmd": 0, "bad_param": 0, "stale_dropped": 0, "other_id": 0, "silent_dropped": 0,
            "replies": 0, "collisions": 0}


class ServoBus:
    """The servos on one wire, sans-IO. ``lock`` guards every servo and ``stats``: the pty
    thread feeds, the simulator thread reads setpoints and writes measurements."""

    def __init__(self, servos=(), reply_latency_ms: float = 1.0):
        self.lock = threading.RLock()
        self._servos: list[Servo] = list(servos)
        self.reply_latency_ms = float(reply_latency_ms)
        self.stats = _new_stats()
        # the clock motions start on (the simulation's, under the simulator); None: feed's now_s
        self.motion_clock: Optional[Callable[[], float]] = None
        self._buf = bytearray()
        self._last_rx_s: Optional[float] = None

    @property
    def servos(self) -> dict[int, Servo]:
        """By id (the last one wins if two share an id, as their replies would collide)."""
        return {s.id: s for s in self._servos}

    def servo(self, servo_id: int) -> Optional[Servo]:
        return self.servos.get(servo_id)

    def add(self, servo: Servo) -> Servo:
        with self.lock:
            self._servos.append(servo)
        return servo

    def update(self, t_s: float) -> None:
        with self.lock:
            for s in self._servos:
                s.update(t_s)

    def feed(self, data: bytes, now_s: float) -> list[tuple[float, bytes]]:
        """Host bytes in; ``[(time to write, reply bytes)]`` out."""
        out: list[tuple[float, bytes]] = []
        with self.lock:
            st = self.stats
            st["rx_bytes"] += len(data)
            if self._buf and self._last_rx_s is not None and now_s - self._last_rx_s > STALE_FRAME_S:
                st["stale_dropped"] += len(self._buf)
                self._buf.clear()
            self._last_rx_s = now_s
            buf = self._buf
            buf += data
            t_cmd = self.motion_clock() if self.motion_clock is not None else now_s
            t_reply = now_s + self.reply_latency_ms / 1000.0
            while True:
                start = buf.find(HEADER)
                if start < 0:
                    # keep a trailing 0x55: it may be the first half of a header
                    keep = 1 if buf[-1:] == b"\x55" else 0
                    st["garbage_bytes"] += len(buf) - keep
                    del buf[:len(buf) - keep]
                    break
                if start:
                    st["garbage_bytes"] += start
                    del buf[:start]
                if len(buf) < 4:
                    break
                length = buf[3]
                if not MIN_LENGTH <= length <= MAX_LENGTH:
                    st["bad_length"] += 1
                    st["garbage_bytes"] += 1
                    del buf[:1]  # resync: this 55 55 was not a header
                    continue
                total = length + 3
                if len(buf) < total:
                    break
                body = bytes(buf[2:total - 1])
                if checksum(body) != buf[total - 1]:
                    st["bad_checksum"] += 1
                    st["garbage_bytes"] += 1
                    del buf[:1]
                    continue
                del buf[:total]
                st["frames"] += 1
                reply = self._dispatch(body[0], body[1], body[2], body[3:], t_cmd)
                for r in reply:
                    out.append((t_reply, r))
        return out

    def _dispatch(self, sid: int, length: int, cmd: int, params: bytes, t_s: float) -> list[bytes]:
        st = self.stats
        want = REQUEST_LENGTH.get(cmd)
        if want is None:
            st["unknown_cmd"] += 1
            return []
        if length != want:
            st["bad_length"] += 1
            return []
        broadcast = sid == BROADCAST_ID
        targets = [s for s in self._servos if broadcast or s.id == sid]
        if not targets:
            st["other_id"] += 1
            return []
        replies = []
        for s in targets:
            if s.silent:
                st["silent_dropped"] += 1
                continue
            r = s.handle(cmd, params, t_s)
            if r is False:
                st["bad_param"] += 1
            elif r is not None and (not broadcast or cmd == ID_READ):
                replies.append(frame(s.id, cmd, r))
        st["replies"] += len(replies)
        if len(replies) > 1:
            st["collisions"] += len(replies) - 1
        return replies


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HingeMap:
    """A hinge joint on a servo: ``q_rad = zero_rad + direction * (units - 500) * 0.24°``."""

    servo_id: int
    zero_rad: float
    direction: int = 1

    def rad(self, units: float) -> float:
        return self.zero_rad + self.direction * (units - CENTRE_UNITS) * UNIT_RAD

    def units(self, q_rad: float) -> float:
        return CENTRE_UNITS + self.direction * (q_rad - self.zero_rad) / UNIT_RAD


@dataclass(frozen=True)
class JointMap:
    """Servo units ↔ arm joints: the contract with the daemon (docs/CONTRACTS.md).

    Hinges (shoulder id 1, elbow id 2, wrist id 3) per ``HingeMap``. Gripper (id 5): open
    fraction = clamp((units − 300) / 400, 0, 1), 300 closed, 700 fully open. DCS slider (id 4, a
    continuous-rotation servo in motor mode driving a pinion of radius ``pinion_radius_m``):
    slider velocity = speed / 1000 × ``slider_max_speed_mps``, + = battery towards body front
    (+x); in servo mode it holds the slider. Its POS_READ is the pinion angle wrapped into 0..1000.
    """

    shoulder: HingeMap = HingeMap(1, 0.85, 1)
    # 0.9, not 0.0: the stow elbow (2.55 rad) must be inside the servo's ±120° (it is 894 units;
    # with 0.0 it would be 1109, out of reach), and the daemon's config.toml says 0.9
    elbow: HingeMap = HingeMap(2, 0.9, 1)
    wrist: HingeMap = HingeMap(3, 0.0, 1)
    slider_id: int = 4
    gripper_id: int = 5
    gripper_closed_units: float = 300.0
    gripper_open_units: float = 700.0
    slider_max_speed_mps: float = 0.15
    pinion_radius_m: float = 0.01

    @property
    def ids(self) -> list[int]:
        return sorted((self.shoulder.servo_id, self.elbow.servo_id, self.wrist.servo_id,
                       self.slider_id, self.gripper_id))

    def gripper_open(self, units: float) -> float:
        span = self.gripper_open_units - self.gripper_closed_units
        return min(max((units - self.gripper_closed_units) / span, 0.0), 1.0)

    def gripper_units(self, open_frac: float) -> float:
        return self.gripper_closed_units + open_frac * (self.gripper_open_units - self.gripper_closed_units)

    def slider_speed_mps(self, motor_speed: int) -> float:
        return motor_speed / 1000.0 * self.slider_max_speed_mps

    def pinion_units(self, slider_m: float) -> float:
        """The pinion's pot reading for a slider position, in 0..1000 (a continuous-rotation
        servo's reading wraps); 500 at slider 0."""
        deg = math.degrees(slider_m / self.pinion_radius_m)
        return (CENTRE_UNITS + deg / UNIT_DEG) % 1000.0


class ArmServos:
    """Servos 1–5 of the arm on one ``ServoBus``, mapped by ``JointMap``.

    The servos belong to their joints as objects, not by id: a servo renumbered with ID_WRITE is
    still the one on the shoulder. They start at the units of ``stow`` (shoulder, elbow, wrist
    rad, gripper open 0..1, slider m) and unloaded, so until the host commands one, its joint
    target stays the stow pose. ``step(t_s, measured)`` takes the measured joints (the dict of
    ``World.arm_joint_positions()``) and returns the five joint targets when they changed."""

    def __init__(self, joint_map: JointMap | None = None, stow=(0.0, 0.0, 0.0, 1.0, 0.0),
                 slider_range_m=(-0.14, 0.14), gripper_max_half_gap_m: float = 0.05,
                 servo_max_speed_dps: float = 375.0, silent_ids=(), reply_latency_ms: float = 1.0):
        jm = joint_map or JointMap()
        self.joint_map = jm
        self.slider_range_m = (float(slider_range_m[0]), float(slider_range_m[1]))
        self.gripper_max_half_gap_m = float(gripper_max_half_gap_m)
        self.bus = ServoBus(reply_latency_ms=reply_latency_ms)
        sh, el, wr, grip, sl = (float(v) for v in stow)

        def mk(sid, units, name):
            return self.bus.add(Servo(sid, units, servo_max_speed_dps, name=name))

        self.shoulder = mk(jm.shoulder.servo_id, jm.shoulder.units(sh), "shoulder")
        self.elbow = mk(jm.elbow.servo_id, jm.elbow.units(el), "elbow")
        self.wrist = mk(jm.wrist.servo_id, jm.wrist.units(wr), "wrist")
        self.slider = mk(jm.slider_id, jm.pinion_units(sl), "slider")
        self.gripper = mk(jm.gripper_id, jm.gripper_units(grip), "gripper")
        for s in self.bus._servos:
            s.silent = s.id in set(silent_ids)
        self.targets = (sh, el, wr, grip, sl)
        self._slider_m = sl
        self._t_last_s: Optional[float] = None

    def step(self, t_s: float, measured: dict) -> Optional[tuple]:
        jm = self.joint_map
        gap = 0.5 * (measured["finger_l"] + measured["finger_r"]) / self.gripper_max_half_gap_m
        dt = 0.0 if self._t_last_s is None else max(0.0, t_s - self._t_last_s)
        self._t_last_s = t_s
        with self.bus.lock:
            self.shoulder.measured_units = jm.shoulder.units(measured["shoulder"])
            self.elbow.measured_units = jm.elbow.units(measured["elbow"])
            self.wrist.measured_units = jm.wrist.units(measured["wrist"])
            self.gripper.measured_units = jm.gripper_units(gap)
            self.slider.measured_units = jm.pinion_units(measured["slider"])
            self.bus.update(t_s)
            # a servo that is not driven (never commanded, unloaded, motor mode) keeps its target
            sh, el, wr, grip, _ = self.targets
            u = self.shoulder.target()
            if u is not None:
                sh = jm.shoulder.rad(u)
            u = self.elbow.target()
            if u is not None:
                el = jm.elbow.rad(u)
            u = self.wrist.target()
            if u is not None:
                wr = jm.wrist.rad(u)
            u = self.gripper.target()
            if u is not None:
                grip = jm.gripper_open(u)
            s = self.slider
            if s.loaded and s.motor_mode and s.motor_speed:
                lo, hi = self.slider_range_m
                self._slider_m = min(max(self._slider_m + jm.slider_speed_mps(s.motor_speed) * dt, lo), hi)
        new = (sh, el, wr, grip, self._slider_m)
        if new == self.targets:
            return None
        self.targets = new
        return new


# ---------------------------------------------------------------------------------------------
class PtyServoBus:
    """A ``ServoBus`` on a pty. With ``echo`` every received byte is written straight back, as a
    bare single-wire UART makes the host hear its own bytes (devices.md §1: the daemon's codec
    must strip it); replies follow ``reply_latency_ms`` after the request."""

    def __init__(self, bus: ServoBus, link_path=None, echo: bool = True, reply_latency_ms: float = 1.0):
        self.bus = bus
        self.echo = bool(echo)
        bus.reply_latency_ms = float(reply_latency_ms)
        self._link = PtyLink(self._on_rx, link_path=link_path, name="servo-bus")

    def _on_rx(self, data: bytes, now_s: float):
        out = [(now_s, data)] if self.echo else []
        out.extend(self.bus.feed(data, now_s))
        return out

    @property
    def path(self) -> str:
        return self._link.path

    @property
    def link(self) -> Optional[str]:
        return self._link.link

    @property
    def stats(self) -> dict:
        with self.bus.lock:
            bus = dict(self.bus.stats)
        return {**bus, "pty": dict(self._link.stats)}

    def close(self) -> None:
        self._link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------------
@dataclass
class LagJoints:
    """Joints that follow their targets with a first-order lag (the standalone bus's stand-in for
    the MuJoCo arm): the ``set_arm_targets`` / ``arm_joint_positions`` half of ``World``."""

    pose: tuple
    gripper_max_half_gap_m: float = 0.05
    tau_s: float = 0.08
    targets: list = field(default_factory=list)
    q: list = field(default_factory=list)

    def __post_init__(self):
        self.targets = list(self.pose)
        self.q = list(self.pose)

    def set_arm_targets(self, *targets) -> None:
        self.targets = list(targets)

    def advance(self, dt_s: float) -> None:
        a = 1.0 - math.exp(-dt_s / self.tau_s)
        self.q = [q + a * (t - q) for q, t in zip(self.q, self.targets)]

    def arm_joint_positions(self) -> dict:
        half = self.q[3] * self.gripper_max_half_gap_m
        return {"shoulder": self.q[0], "elbow": self.q[1], "wrist": self.q[2], "finger_l": half,
                "finger_r": half, "slider": self.q[4]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m aerograsp_sitl.servo_bus",
                                 description="the arm's LX-15D servos 1-5 on a pty, standalone (bring-up)")
    ap.add_argument("--link", help="make this symlink point at the pty")
    ap.add_argument("--no-echo", action="store_true", help="do not echo the host's bytes (a two-wire adapter)")
    ap.add_argument("--latency-ms", type=float, default=1.0, help="reply latency (default 1.0)")
    args = ap.parse_args(argv)
    if not 0.0 <= args.latency_ms <= 1000.0:
        print("servo_bus: --latency-ms must be in [0, 1000]", file=sys.stderr)
        return 2
    # the stow pose and ranges are the world's, but its physics is not needed here
    from .world import GRIPPER_MAX_HALF_GAP_M, SLIDER_RANGE_M, STOW

    arm = ArmServos(stow=STOW, slider_range_m=SLIDER_RANGE_M, gripper_max_half_gap_m=GRIPPER_MAX_HALF_GAP_M)
    joints = LagJoints(STOW, GRIPPER_MAX_HALF_GAP_M)
    try:
        pty = PtyServoBus(arm.bus, link_path=args.link, echo=not args.no_echo, reply_latency_ms=args.latency_ms)
    except OSError as e:
        print(f"servo_bus: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps({"event": "ready", "path": pty.path, "link": pty.link, "ids": arm.joint_map.ids,
                      "echo": pty.echo}), flush=True)
    period_s = 0.01
    t_last = time.monotonic()
    try:
        while not stop.wait(period_s):
            now = time.monotonic()
            joints.advance(now - t_last)
            t_last = now
            targets = arm.step(now, joints.arm_joint_positions())
            if targets is not None:
                joints.set_arm_targets(*targets)
    finally:
        stats = pty.stats
        pty.close()
    print(json.dumps({"event": "stopped", **stats}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
