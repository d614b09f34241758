"""The LX-15D bus emulator (servo_bus.py): devices.md's test vectors, every command, the parser's
resync and drop counting, broadcast, the servo model (move time, speed limit, limits, offset,
unload, motor mode), the joint map, the pty shell with and without echo, a third-party client
(lewansoul-lx16a) and the ``python -m`` bring-up entry point."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import serial

from aerograsp_sitl import servo_bus as sb
from aerograsp_sitl.servo_bus import (BROADCAST_ID, ArmServos, JointMap, PtyServoBus, Servo, ServoBus, frame, i16,
                                      u16)

SITL = Path(__file__).resolve().parent.parent


def hx(s: str) -> bytes:
    return bytes.fromhex(s)


def bus_of(*ids, latency_ms=1.0, **kw) -> ServoBus:
    return ServoBus([Servo(i, **kw) for i in ids], reply_latency_ms=latency_ms)


def ask(bus: ServoBus, data: bytes, now=10.0) -> list[bytes]:
    return [b for _, b in bus.feed(data, now)]


def params_of(reply: bytes) -> bytes:
    return reply[5:-1]


# ---------------------------------------------------------------------------------------------
# devices.md §1 test vectors
VECTORS = [
    ("VIN_READ id1", frame(1, sb.VIN_READ), "55 55 01 03 1B E0"),
    ("POS_READ id1", frame(1, sb.POS_READ), "55 55 01 03 1C DF"),
    ("MOVE_TIME_WRITE id1 500 1000", frame(1, sb.MOVE_TIME_WRITE, u16(500) + u16(1000)),
     "55 55 01 07 01 F4 01 E8 03 16"),
    ("MOVE_START broadcast", frame(BROADCAST_ID, sb.MOVE_START), "55 55 FE 03 0B F3"),
    ("ID_READ broadcast", frame(BROADCAST_ID, sb.ID_READ), "55 55 FE 03 0E F0"),
    ("POS reply -5", frame(1, sb.POS_READ, i16(-5)), "55 55 01 05 1C FB FF E3"),
    ("VIN reply 7400", frame(1, sb.VIN_READ, u16(7400)), "55 55 01 05 1B E8 1C DA"),
    ("MOTOR_MODE id4 -500", frame(4, sb.OR_MOTOR_MODE_WRITE, bytes((1, 0)) + i16(-500)),
     "55 55 04 07 1D 01 00 0C FE CC"),
    ("LOAD id1 on", frame(1, sb.LOAD_OR_UNLOAD_WRITE, b"\x01"), "55 55 01 04 1F 01 DA"),
    ("OFFSET_ADJUST id1 -10", frame(1, sb.ANGLE_OFFSET_ADJUST, bytes(((-10) & 0xFF,))), "55 55 01 04 11 F6 F3"),
]


@pytest.mark.parametrize("name,built,expected", VECTORS, ids=[v[0] for v in VECTORS])
def test_frame_builder_matches_the_vectors(name, built, expected):
    assert built == hx(expected)


def test_the_bus_answers_the_vectors_byte_for_byte():
    bus = bus_of(1, 4)
    s1 = bus.servo(1)
    s1.measured_units = -5.0
    assert ask(bus, hx("55 55 01 03 1C DF")) == [hx("55 55 01 05 1C FB FF E3")]
    assert ask(bus, hx("55 55 01 03 1B E0")) == [hx("55 55 01 05 1B E8 1C DA")]
    # the write vectors act and say nothing
    s1.measured_units = None
    assert ask(bus, hx("55 55 01 04 1F 01 DA")) == [] and s1.loaded
    assert ask(bus, hx("55 55 01 04 11 F6 F3")) == [] and s1.offset_units == -10
    assert ask(bus, hx("55 55 04 07 1D 01 00 0C FE CC")) == []
    s4 = bus.servo(4)
    assert s4.motor_mode and s4.motor_speed == -500 and s4.loaded
    assert ask(bus, hx("55 55 01 07 01 F4 01 E8 03 16"), now=20.0) == []
    assert s1.last_move == (500, 1000)
    # broadcast ID_READ is answered (by each servo), broadcast MOVE_START is not
    assert ask(bus, hx("55 55 FE 03 0E F0")) == [frame(1, sb.ID_READ, b"\x01"), frame(4, sb.ID_READ, b"\x04")]
    assert ask(bus, hx("55 55 FE 03 0B F3")) == []
    assert bus.stats["frames"] == 8 and bus.stats["collisions"] == 1


def test_replies_are_due_after_the_latency_and_carry_the_same_cmd():
    bus = bus_of(7, latency_ms=2.5)
    out = bus.feed(frame(7, sb.TEMP_READ), 100.0)
    assert len(out) == 1
    t, reply = out[0]
    assert t == pytest.approx(100.0025)
    assert reply == frame(7, sb.TEMP_READ, bytes((35,)))


# ---------------------------------------------------------------------------------------------
# every command: writes then their reads, and the reads' defaults
def test_every_read_has_its_default():
    bus = bus_of(1)
    expect = {
        sb.MOVE_TIME_READ: u16(500) + u16(0),
        sb.MOVE_TIME_WAIT_READ: u16(500) + u16(0),
        sb.ID_READ: b"\x01",
        sb.ANGLE_OFFSET_READ: b"\x00",
        sb.ANGLE_LIMIT_READ: u16(0) + u16(1000),
        sb.VIN_LIMIT_READ: u16(4500) + u16(12000),
        sb.TEMP_MAX_LIMIT_READ: bytes((85,)),
        sb.TEMP_READ: bytes((35,)),
        sb.VIN_READ: u16(7400),
        sb.POS_READ: i16(500),
        sb.OR_MOTOR_MODE_READ: bytes((0, 0)) + i16(0),
        sb.LOAD_OR_UNLOAD_READ: b"\x00",
        sb.LED_CTRL_READ: b"\x00",
        sb.LED_ERROR_READ: b"\x07",
    }
    for cmd, params in expect.items():
        assert ask(bus, frame(1, cmd)) == [frame(1, cmd, params)], cmd


WRITE_READ = [
    (sb.MOVE_TIME_WRITE, u16(700) + u16(300), sb.MOVE_TIME_READ, u16(700) + u16(300)),
    (sb.MOVE_TIME_WAIT_WRITE, u16(250) + u16(800), sb.MOVE_TIME_WAIT_READ, u16(250) + u16(800)),
    (sb.ANGLE_OFFSET_ADJUST, bytes(((-125) & 0xFF,)), sb.ANGLE_OFFSET_READ, bytes(((-125) & 0xFF,))),
    (sb.ANGLE_LIMIT_WRITE, u16(100) + u16(900), sb.ANGLE_LIMIT_READ, u16(100) + u16(900)),
    (sb.VIN_LIMIT_WRITE, u16(6000) + u16(8400), sb.VIN_LIMIT_READ, u16(6000) + u16(8400)),
    (sb.TEMP_MAX_LIMIT_WRITE, bytes((70,)), sb.TEMP_MAX_LIMIT_READ, bytes((70,))),
    (sb.OR_MOTOR_MODE_WRITE, bytes((1, 0)) + i16(-1000), sb.OR_MOTOR_MODE_READ, bytes((1, 0)) + i16(-1000)),
    (sb.LOAD_OR_UNLOAD_WRITE, b"\x01", sb.LOAD_OR_UNLOAD_READ, b"\x01"),
    (sb.LED_CTRL_WRITE, b"\x01", sb.LED_CTRL_READ, b"\x01"),
    (sb.LED_ERROR_WRITE, b"\x02", sb.LED_ERROR_READ, b"\x02"),
]


@pytest.mark.parametrize("wcmd,wp,rcmd,rp", WRITE_READ, ids=[str(w[0]) for w in WRITE_READ])
def test_each_write_is_read_back(wcmd, wp, rcmd, rp):
    bus = bus_of(3)
    assert ask(bus, frame(3, wcmd, wp)) == []
    assert ask(bus, frame(3, rcmd)) == [frame(3, rcmd, rp)]
    assert bus.stats["bad_param"] == 0


@pytest.mark.parametrize("cmd,params", [
    (sb.ANGLE_LIMIT_WRITE, u16(900) + u16(100)),  # min >= max
    (sb.ANGLE_LIMIT_WRITE, u16(0) + u16(1001)),
    (sb.VIN_LIMIT_WRITE, u16(4000) + u16(8000)),
    (sb.TEMP_MAX_LIMIT_WRITE, bytes((101,))),
    (sb.OR_MOTOR_MODE_WRITE, bytes((2, 0)) + i16(0)),
    (sb.OR_MOTOR_MODE_WRITE, bytes((1, 0)) + i16(1001)),
    (sb.LOAD_OR_UNLOAD_WRITE, b"\x02"),
    (sb.LED_ERROR_WRITE, b"\x08"),
    (sb.ID_WRITE, bytes((254,))),
    (sb.ANGLE_OFFSET_ADJUST, bytes((126,))),
])
def test_bad_parameters_are_ignored_and_counted(cmd, params):
    bus = bus_of(1)
    before = {c: ask(bus, frame(1, c)) for c in (sb.ANGLE_LIMIT_READ, sb.VIN_LIMIT_READ, sb.TEMP_MAX_LIMIT_READ,
                                                 sb.OR_MOTOR_MODE_READ, sb.LOAD_OR_UNLOAD_READ, sb.LED_ERROR_READ,
                                                 sb.ANGLE_OFFSET_READ)}
    assert ask(bus, frame(1, cmd, params)) == []
    assert bus.stats["bad_param"] == 1
    assert bus.servo(1) is not None  # the id did not change
    for c, r in before.items():
        assert ask(bus, frame(1, c)) == r


def test_id_write_renumbers_and_the_new_id_answers():
    bus = bus_of(1, 2)
    assert ask(bus, frame(1, sb.ID_WRITE, bytes((9,)))) == []
    assert ask(bus, frame(1, sb.ID_READ)) == []
    assert ask(bus, frame(9, sb.ID_READ)) == [frame(9, sb.ID_READ, b"\x09")]
    assert bus.stats["other_id"] == 1


def test_offset_write_saves_the_adjusted_offset():
    bus = bus_of(1)
    ask(bus, frame(1, sb.ANGLE_OFFSET_ADJUST, bytes((20,))))
    s = bus.servo(1)
    assert s.saved_offset_units == 0
    ask(bus, frame(1, sb.ANGLE_OFFSET_WRITE))
    assert s.saved_offset_units == 20


def test_move_wait_then_start_and_stop():
    bus = bus_of(1, 2)
    ask(bus, frame(1, sb.MOVE_TIME_WAIT_WRITE, u16(800) + u16(1000)), now=0.0)
    s1 = bus.servo(1)
    s1.update(0.5)
    assert s1.setpoint_at(0.5) == 500.0 and not s1.loaded  # held until MOVE_START
    ask(bus, frame(BROADCAST_ID, sb.MOVE_START), now=1.0)
    assert s1.loaded and s1.setpoint_at(1.5) == pytest.approx(650.0)
    assert bus.servo(2).setpoint_at(2.0) == 500.0  # no preset: MOVE_START does nothing
    ask(bus, frame(1, sb.MOVE_STOP), now=1.5)
    assert s1.setpoint_at(3.0) == pytest.approx(650.0)


# ---------------------------------------------------------------------------------------------
# the parser
def test_a_bad_checksum_is_dropped_and_counted():
    bus = bus_of(1)
    bad = bytearray(frame(1, sb.POS_READ))
    bad[-1] ^= 0xFF
    assert ask(bus, bytes(bad)) == []
    assert bus.stats["bad_checksum"] == 1
    assert ask(bus, frame(1, sb.POS_READ)) == [frame(1, sb.POS_READ, i16(500))]


def test_resync_after_garbage_and_split_frames():
    bus = bus_of(1)
    garbage = bytes([0x00, 0x55, 0x13, 0x55, 0x55, 0x01, 0x55, 0x55, 0x55, 0xFF, 0x02])
    stream = garbage + frame(1, sb.VIN_READ) + b"\x55" + frame(1, sb.POS_READ)
    out = []
    for i in range(len(stream)):  # one byte at a time, as a slow UART delivers them
        out += ask(bus, stream[i:i + 1], now=1.0 + i * 1e-4)
    assert out == [frame(1, sb.VIN_READ, u16(7400)), frame(1, sb.POS_READ, i16(500))]
    assert bus.stats["frames"] == 2 and bus.stats["garbage_bytes"] >= len(garbage)


def test_random_garbage_never_raises_and_the_bus_still_answers():
    import random

    rng = random.Random(5)
    bus = bus_of(1, 2, 3, 4, 5)
    for _ in range(300):
        ask(bus, bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))), now=1.0)
    ask(bus, b"\x00" * 12, now=2.0)  # flush any half frame the garbage left
    assert ask(bus, frame(2, sb.ID_READ), now=2.0) == [frame(2, sb.ID_READ, b"\x02")]


def test_wrong_length_for_the_command_and_unknown_commands_are_counted():
    bus = bus_of(1)
    # MOVE_START with a stray parameter byte (a public library's bug), a valid checksum
    assert ask(bus, frame(1, sb.MOVE_START, b"\x00")) == []
    assert ask(bus, frame(1, sb.POS_READ, b"\x00")) == []
    assert bus.stats["bad_length"] == 2
    for cmd in (3, 9, 15, 37, 200):
        assert ask(bus, frame(1, cmd)) == []
    assert bus.stats["unknown_cmd"] == 5
    # a Length byte outside 3..7 is not a frame at all: resync behind it
    assert ask(bus, hx("55 55 01 09") + frame(1, sb.ID_READ)) == [frame(1, sb.ID_READ, b"\x01")]
    assert bus.stats["bad_length"] == 3


def test_a_stale_half_frame_is_dropped():
    bus = bus_of(1)
    ask(bus, frame(1, sb.POS_READ)[:3], now=1.0)
    assert ask(bus, frame(1, sb.POS_READ), now=1.2) == [frame(1, sb.POS_READ, i16(500))]
    assert bus.stats["stale_dropped"] == 3


def test_broadcast_all_act_none_replies_except_id_read():
    bus = bus_of(1, 2, 3)
    assert ask(bus, frame(BROADCAST_ID, sb.MOVE_TIME_WRITE, u16(600) + u16(0)), now=0.0) == []
    for sid in (1, 2, 3):
        assert bus.servo(sid).last_move == (600, 0) and bus.servo(sid).loaded
    for cmd in (sb.POS_READ, sb.VIN_READ, sb.TEMP_READ, sb.MOVE_TIME_READ):
        assert ask(bus, frame(BROADCAST_ID, cmd)) == []
    assert ask(bus, frame(BROADCAST_ID, sb.LOAD_OR_UNLOAD_WRITE, b"\x00")) == []
    assert not any(s.loaded for s in bus.servos.values())
    single = bus_of(6)
    assert ask(single, frame(BROADCAST_ID, sb.ID_READ)) == [frame(6, sb.ID_READ, b"\x06")]


def test_a_silent_servo_neither_acts_nor_answers():
    bus = bus_of(1, 2)
    bus.servo(2).silent = True
    assert ask(bus, frame(2, sb.POS_READ)) == []
    ask(bus, frame(2, sb.MOVE_TIME_WRITE, u16(900) + u16(0)))
    assert bus.servo(2).last_move == (500, 0)
    assert ask(bus, frame(1, sb.POS_READ)) != []
    assert bus.stats["silent_dropped"] == 2


# ---------------------------------------------------------------------------------------------
# the servo model
def test_move_time_interpolates_linearly():
    s = Servo(1, 500)
    s.move(600, 1000, 10.0)
    assert s.setpoint_at(10.0) == pytest.approx(500.0)
    assert s.setpoint_at(10.25) == pytest.approx(525.0)
    assert s.setpoint_at(10.5) == pytest.approx(550.0)
    assert s.setpoint_at(11.0) == pytest.approx(600.0)
    assert s.setpoint_at(99.0) == pytest.approx(600.0)
    # a new move starts from where the setpoint is now
    s.move(500, 100, 10.5)
    assert s.setpoint_at(10.5) == pytest.approx(550.0) and s.setpoint_at(10.6) == pytest.approx(500.0)


def test_the_speed_limit_caps_a_fast_move():
    s = Servo(1, 0, max_speed_dps=375.0)
    s.move(1000, 0, 0.0)  # 240° asked at once: 240 / 375 = 0.64 s
    assert s.setpoint_at(0.32) == pytest.approx(500.0, abs=0.5)
    assert s.setpoint_at(0.6399) < 1000.0 and s.setpoint_at(0.6401) == 1000.0
    slow = Servo(1, 0, max_speed_dps=60.0)
    slow.move(250, 100, 0.0)  # 60° at 60°/s: one second, not 0.1
    assert slow.setpoint_at(0.5) == pytest.approx(125.0)


def test_limits_clamp_the_command():
    bus = bus_of(1)
    ask(bus, frame(1, sb.ANGLE_LIMIT_WRITE, u16(200) + u16(800)))
    ask(bus, frame(1, sb.MOVE_TIME_WRITE, u16(1000) + u16(0)), now=0.0)
    s = bus.servo(1)
    s.update(5.0)
    assert s.target() == 800.0
    ask(bus, frame(1, sb.MOVE_TIME_WRITE, u16(5) + u16(0)), now=5.0)
    s.update(10.0)
    assert s.target() == 200.0


def test_offset_is_added_to_the_command_and_removed_from_the_reading():
    bus = bus_of(1)
    s = bus.servo(1)
    ask(bus, frame(1, sb.ANGLE_OFFSET_ADJUST, bytes(((-10) & 0xFF,))))
    ask(bus, frame(1, sb.MOVE_TIME_WRITE, u16(600) + u16(0)), now=0.0)
    s.update(5.0)
    assert s.target() == 590.0  # the joint is driven 10 units short
    s.measured_units = 590.2
    assert ask(bus, frame(1, sb.POS_READ), now=5.0) == [frame(1, sb.POS_READ, i16(600))]


def test_pos_read_is_the_measurement_quantised_and_may_be_negative():
    bus = bus_of(1)
    s = bus.servo(1)
    for measured, reported in ((123.4, 123), (123.6, 124), (-3.7, -4), (1012.0, 1012)):
        s.measured_units = measured
        assert params_of(ask(bus, frame(1, sb.POS_READ))[0]) == i16(reported)


def test_unload_stops_driving_and_load_holds_where_measured():
    s = Servo(1, 500)
    assert s.target() is None  # power-on: unloaded
    s.move(700, 0, 0.0)  # a move loads it
    s.update(1.0)
    assert s.loaded and s.target() == 700.0
    s.handle(sb.LOAD_OR_UNLOAD_WRITE, b"\x00", 1.0)
    assert s.target() is None
    s.measured_units = 680.0  # it sagged while limp
    s.handle(sb.LOAD_OR_UNLOAD_WRITE, b"\x01", 2.0)
    s.update(2.0)
    assert s.target() == pytest.approx(680.0)


def test_motor_mode_drives_no_position_and_back_holds():
    s = Servo(4, 500)
    s.handle(sb.OR_MOTOR_MODE_WRITE, bytes((1, 0)) + i16(300), 0.0)
    assert s.motor_mode and s.motor_speed == 300 and s.target() is None
    s.move(900, 0, 0.1)  # ignored in motor mode
    s.handle(sb.MOVE_STOP, b"", 0.2)
    assert s.motor_speed == 0
    s.measured_units = 123.0
    s.handle(sb.OR_MOTOR_MODE_WRITE, bytes((0, 0)) + i16(0), 0.3)
    s.update(0.3)
    assert not s.motor_mode and s.target() == pytest.approx(123.0)


def test_voltage_outside_its_limits_unloads_the_servo():
    bus = bus_of(1)
    s = bus.servo(1)
    ask(bus, frame(1, sb.LOAD_OR_UNLOAD_WRITE, b"\x01"))
    assert s.loaded
    s.set_vin_mv(5000)
    ask(bus, frame(1, sb.VIN_LIMIT_WRITE, u16(6500) + u16(8400)))
    assert not s.loaded and s.faults == sb.ERR_OVER_VOLTAGE
    assert params_of(ask(bus, frame(1, sb.VIN_READ))[0]) == u16(5000)
    s.set_vin_mv(7400)
    s.set_temp_c(90)
    assert s.faults == sb.ERR_OVER_TEMPERATURE
    assert params_of(ask(bus, frame(1, sb.TEMP_READ))[0]) == bytes((90,))


# ---------------------------------------------------------------------------------------------
# the joint map and the arm's five servos
def test_joint_map_defaults():
    jm = JointMap()
    assert jm.ids == [1, 2, 3, 4, 5]
    assert jm.shoulder.rad(500) == pytest.approx(0.85)
    assert jm.shoulder.rad(600) == pytest.approx(0.85 + math.radians(24.0))
    assert jm.shoulder.units(jm.shoulder.rad(321.0)) == pytest.approx(321.0)
    assert jm.wrist.rad(250) == pytest.approx(math.radians(-60.0))
    assert (jm.gripper_open(300), jm.gripper_open(500), jm.gripper_open(700)) == (0.0, 0.5, 1.0)
    assert jm.gripper_open(100) == 0.0 and jm.gripper_open(1000) == 1.0
    assert jm.slider_speed_mps(-500) == pytest.approx(-0.075)
    # the pinion (r = 1 cm): 500 at 0, 240° of turn = 1000 units = 4.19 cm of travel, then it wraps
    assert jm.pinion_units(0.0) == pytest.approx(500.0)
    assert jm.pinion_units(math.radians(24.0) * 0.01) == pytest.approx(600.0)
    assert jm.pinion_units(math.radians(240.0) * 0.01) == pytest.approx(500.0)
    assert 0.0 <= jm.pinion_units(-0.14) < 1000.0
    flipped = sb.HingeMap(1, 0.2, -1)
    assert flipped.rad(600) == pytest.approx(0.2 - math.radians(24.0))


def test_the_stow_pose_is_inside_every_servos_range():
    from aerograsp_sitl.world import STOW

    arm = ArmServos(stow=STOW)
    for s in (arm.shoulder, arm.elbow, arm.wrist, arm.gripper):
        assert 0.0 <= s.setpoint_at(0.0) <= 1000.0, s.name
    assert arm.elbow.setpoint_at(0.0) == pytest.approx(500 + (2.55 - 0.9) / sb.UNIT_RAD)


def _measured(q):
    half = q[3] * 0.05
    return {"shoulder": q[0], "elbow": q[1], "wrist": q[2], "finger_l": half, "finger_r": half, "slider": q[4]}


def test_arm_servos_hold_the_stow_pose_until_commanded():
    stow = (0.5, 2.55, 0.0, 1.0, 0.0)
    arm = ArmServos(stow=stow)
    assert arm.step(0.0, _measured(stow)) is None and arm.targets == stow
    # a LOAD alone holds where measured (a little sag), a move drives the joint
    arm.bus.feed(frame(1, sb.MOVE_TIME_WRITE, u16(500) + u16(1000)), 0.0)
    arm.bus.feed(frame(5, sb.MOVE_TIME_WRITE, u16(300) + u16(0)), 0.0)
    t = arm.step(0.5, _measured(stow))
    assert t[0] == pytest.approx(0.5 + (0.85 - 0.5) / 2, abs=1e-6) and t[1:3] == stow[1:3]
    t = arm.step(1.0, _measured(stow))
    assert t[0] == pytest.approx(0.85) and t[3] == 0.0


def test_slider_motor_mode_integrates_and_clamps():
    arm = ArmServos(stow=(0.5, 2.55, 0.0, 1.0, 0.0), slider_range_m=(-0.14, 0.14))
    m = _measured((0.5, 2.55, 0.0, 1.0, 0.0))
    arm.step(0.0, m)
    arm.bus.feed(frame(4, sb.OR_MOTOR_MODE_WRITE, bytes((1, 0)) + i16(500)), 0.0)
    for k in range(1, 101):  # 1 s at 100 Hz, 0.075 m/s
        arm.step(k * 0.01, m)
    assert arm.targets[4] == pytest.approx(0.075, abs=1e-9)
    arm.bus.feed(frame(4, sb.OR_MOTOR_MODE_WRITE, bytes((1, 0)) + i16(1000)), 1.0)
    for k in range(101, 301):
        arm.step(k * 0.01, m)
    assert arm.targets[4] == pytest.approx(0.14)  # clamped at the rail's end
    # servo mode holds it; a position command to id 4 does not move the battery
    arm.bus.feed(frame(4, sb.OR_MOTOR_MODE_WRITE, bytes((0, 0)) + i16(0)), 3.0)
    arm.bus.feed(frame(4, sb.MOVE_TIME_WRITE, u16(100) + u16(0)), 3.0)
    arm.step(4.0, m)
    assert arm.targets[4] == pytest.approx(0.14)
    # the POS_READ of id 4 is the measured pinion, wrapped
    m["slider"] = 0.02
    arm.step(4.01, m)
    pos = int.from_bytes(params_of(arm.bus.feed(frame(4, sb.POS_READ), 4.01)[0][1]), "little", signed=True)
    assert pos == round((500 + math.degrees(2.0) / 0.24) % 1000)


def test_a_servo_renumbered_stays_on_its_joint():
    stow = (0.5, 2.55, 0.0, 1.0, 0.0)
    arm = ArmServos(stow=stow)
    arm.bus.feed(frame(3, sb.ID_WRITE, bytes((33,))), 0.0)
    arm.bus.feed(frame(33, sb.MOVE_TIME_WRITE, u16(750) + u16(0)), 0.0)
    t = arm.step(2.0, _measured(stow))
    assert t[2] == pytest.approx(math.radians(60.0))


# ---------------------------------------------------------------------------------------------
# the pty shell
def _read_exact(port: serial.Serial, n: int, timeout_s: float = 2.0) -> bytes:
    buf = b""
    deadline = time.monotonic() + timeout_s
    while len(buf) < n and time.monotonic() < deadline:
        buf += port.read(n - len(buf))
    return buf


def test_pty_echo_on_hears_its_own_bytes_then_the_reply(tmp_path):
    link = tmp_path / "ttyLX"
    bus = ServoBus([Servo(1)])
    with PtyServoBus(bus, link_path=link, echo=True, reply_latency_ms=1.0) as pty:
        assert os.path.islink(link) and os.readlink(link) == pty.path
        with serial.Serial(str(link), 115200, timeout=0.5) as port:
            req = frame(1, sb.VIN_READ)
            t0 = time.monotonic()
            port.write(req)
            got = _read_exact(port, len(req) + 8)
            rtt_ms = (time.monotonic() - t0) * 1000.0
            assert got == req + frame(1, sb.VIN_READ, u16(7400))
            assert rtt_ms >= 1.0  # the reply waits out the latency
            port.write(frame(1, sb.MOVE_TIME_WRITE, u16(600) + u16(0)))  # a write: only its echo
            assert _read_exact(port, 10) == frame(1, sb.MOVE_TIME_WRITE, u16(600) + u16(0))
            port.timeout = 0.1
            assert port.read(1) == b""
    assert not os.path.lexists(link)  # close() removes the link


def test_pty_echo_off_sends_only_replies_and_survives_garbage_and_reopen():
    import random

    rng = random.Random(3)
    bus = ServoBus([Servo(2)])
    with PtyServoBus(bus, echo=False, reply_latency_ms=0.0) as pty:
        with serial.Serial(pty.path, 115200, timeout=0.3) as port:
            port.write(bytes(rng.randrange(256) for _ in range(2000)))
            time.sleep(0.1)  # let the garbage's half frame go stale
            port.reset_input_buffer()
            port.write(frame(2, sb.ID_READ))
            assert _read_exact(port, 7) == frame(2, sb.ID_READ, b"\x02")
        # a client closing the port must not break the master (the slave stays open here)
        time.sleep(0.05)
        with serial.Serial(pty.path, 115200, timeout=0.3) as port:
            port.write(frame(2, sb.POS_READ))
            assert _read_exact(port, 8) == frame(2, sb.POS_READ, i16(500))
        st = pty.stats
        assert st["pty"]["errors"] == 0 and st["frames"] >= 2


def test_pty_link_replaces_a_stale_symlink_but_never_a_file(tmp_path):
    link = tmp_path / "bus"
    os.symlink("/nonexistent", link)
    with PtyServoBus(ServoBus([Servo(1)]), link_path=link) as pty:
        assert os.readlink(link) == pty.path
    plain = tmp_path / "file"
    plain.write_text("keep")
    with pytest.raises(FileExistsError):
        PtyServoBus(ServoBus([Servo(1)]), link_path=plain)
    assert plain.read_text() == "keep"


def test_a_third_party_client_drives_the_emulator():
    """lewansoul-lx16a (PyPI), on pyserial; it does not strip an echo, so the bus runs without one
    (as behind a tri-state buffer adapter)."""
    import lewansoul_lx16a

    arm = ArmServos(stow=(0.5, 2.55, 0.0, 1.0, 0.0))
    with PtyServoBus(arm.bus, echo=False, reply_latency_ms=1.0) as pty:
        with serial.Serial(pty.path, 115200, timeout=1.0) as port:
            ctl = lewansoul_lx16a.ServoController(port, timeout=1.0)
            shoulder = ctl.servo(1)
            assert shoulder.get_position() == round(JointMap().shoulder.units(0.5))
            assert ctl.get_voltage(2) == 7400
            assert ctl.get_temperature(3) == 35
            shoulder.move(640, 500)
            time.sleep(0.05)  # 224 units in 0.5 s: on the way
            assert 420 < shoulder.get_position() < 640
            time.sleep(0.5)
            assert shoulder.get_position() == 640
            assert shoulder.get_prepared_move() == (640, 500)
            ctl.set_motor_mode(4, -250)
            assert ctl.get_motor_speed(4) == -250
            assert ctl.is_motor_on(4)


# ---------------------------------------------------------------------------------------------
def test_the_python_m_entry_point(tmp_path):
    link = tmp_path / "ttyARM"
    proc = subprocess.Popen([sys.executable, "-m", "aerograsp_sitl.servo_bus", "--link", str(link),
                             "--latency-ms", "0.5"], cwd=SITL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        line = {}
        reader = threading.Thread(target=lambda: line.update(json.loads(proc.stdout.readline() or "{}")),
                                  daemon=True)
        reader.start()
        reader.join(20.0)
        assert line.get("event") == "ready", proc.stderr.read() if proc.poll() is not None else line
        assert line["ids"] == [1, 2, 3, 4, 5] and line["echo"] is True
        assert line["link"] == str(link) and os.readlink(link) == line["path"]
        with serial.Serial(str(link), 115200, timeout=1.0) as port:
            stow_units = round(JointMap().shoulder.units(0.5))
            req = frame(1, sb.POS_READ)
            port.write(req)
            assert _read_exact(port, 14) == req + frame(1, sb.POS_READ, i16(stow_units))
            port.write(frame(1, sb.MOVE_TIME_WRITE, u16(600) + u16(200)))
            _read_exact(port, 10)
            time.sleep(1.0)  # the move (0.2 s) and the lag (tau 0.08 s) are over
            port.write(req)
            got = _read_exact(port, 14)
            pos = int.from_bytes(got[-3:-1], "little", signed=True)
            assert abs(pos - 600) <= 1, got.hex(" ")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        stopped = json.loads(out.strip().splitlines()[-1])
        assert stopped["event"] == "stopped" and stopped["frames"] == 3
        assert not os.path.lexists(link)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
