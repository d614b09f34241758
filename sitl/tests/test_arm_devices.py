"""The arm's devices in the simulator (arm_devices.py) with a real MuJoCo ``World``: the arm boots
stowed, bytes on the servo pty move the MuJoCo joints, POS_READ and the GY-53 read the measured
ones; the scenario's ``[arm]`` table; the stand-in simulator's wiring; the harness's daemon config;
and the pty's reply latency while a simulator loop runs."""

from __future__ import annotations

import math
import os
import statistics
import threading
import time

import numpy as np
import pytest
import serial

from aerograsp_sitl import harness
from aerograsp_sitl import servo_bus as sb
from aerograsp_sitl.arm_devices import ArmDevices, check_config
from aerograsp_sitl.gy53_emu import gy53_command
from aerograsp_sitl.scenario import ScenarioError, parse_scenario
from aerograsp_sitl.servo_bus import JointMap, frame, i16, u16
from aerograsp_sitl.world import STOW, World

JM = JointMap()
ZERO_MOTORS = np.zeros(6)


@pytest.fixture
def world():
    w = World({}, seed=0)
    w.reset()
    yield w
    w.close()


@pytest.fixture
def arm(world):
    a = ArmDevices(world, {}, seed=1)
    yield a
    a.close()


def run_for(world, arm, seconds):
    """What the simulators do: two physics steps, then one lockstep step with the arm."""
    for _ in range(int(round(seconds / (2 * world.dt_s)))):
        world.step(ZERO_MOTORS)
        world.step(ZERO_MOTORS)
        arm.step(world.time_s)


def read_n(port, n, timeout_s=2.0):
    buf = b""
    deadline = time.monotonic() + timeout_s
    while len(buf) < n and time.monotonic() < deadline:
        buf += port.read(n - len(buf))
    return buf


def send(port, req: bytes, reply_len: int = 0) -> bytes:
    """Write a request on the echoing bus; return its reply (the echo read and checked first, which
    also proves the emulator has acted on it)."""
    port.write(req)
    assert read_n(port, len(req)) == req, "no echo"
    return read_n(port, reply_len) if reply_len else b""


def pos_read(port, sid) -> int:
    r = send(port, frame(sid, sb.POS_READ), 8)
    assert len(r) == 8 and r[:5] == bytes((0x55, 0x55, sid, 5, sb.POS_READ)), r.hex(" ")
    return int.from_bytes(r[5:7], "little", signed=True)


def test_the_arm_boots_stowed_and_pos_read_is_the_measured_joint(world, arm):
    run_for(world, arm, 0.5)
    q = world.arm_joint_positions()
    for name, stow in (("shoulder", STOW[0]), ("elbow", STOW[1]), ("wrist", STOW[2]), ("slider", STOW[4])):
        assert q[name] == pytest.approx(stow, abs=0.03), name
    assert q["finger_l"] == pytest.approx(STOW[3] * 0.05, abs=1e-3)
    with serial.Serial(arm.ptys()["servo_bus"], 115200, timeout=0.5) as port:
        assert pos_read(port, 1) == round(JM.shoulder.units(q["shoulder"]))
        assert pos_read(port, 2) == round(JM.elbow.units(q["elbow"]))
        assert pos_read(port, 3) == round(JM.wrist.units(q["wrist"]))
        assert pos_read(port, 5) == round(JM.gripper_units(q["finger_l"] / 0.05))
        assert pos_read(port, 4) == 500  # the pinion at slider 0
        # never commanded: unloaded, and the world still holds the stow pose
        assert send(port, frame(1, sb.LOAD_OR_UNLOAD_READ), 7)[5] == 0
    assert arm.servos.targets == STOW


def test_a_move_on_the_pty_moves_the_mujoco_joint(world, arm):
    with serial.Serial(arm.ptys()["servo_bus"], 115200, timeout=0.5) as port:
        send(port, frame(3, sb.MOVE_TIME_WRITE, u16(750) + u16(200)))  # wrist +60° in 0.2 s
        send(port, frame(5, sb.MOVE_TIME_WRITE, u16(300) + u16(0)))  # gripper closed
        run_for(world, arm, 0.1)
        mid = world.arm_joint_positions()["wrist"]
        assert 0.05 < mid < math.radians(60.0) - 0.05  # on its way, not there yet
        run_for(world, arm, 1.0)
        q = world.arm_joint_positions()
        assert q["wrist"] == pytest.approx(math.radians(60.0), abs=0.03)
        assert q["finger_l"] < 0.003 and q["finger_r"] < 0.003
        assert pos_read(port, 3) == round(JM.wrist.units(q["wrist"]))
        assert abs(pos_read(port, 3) - 750) <= 8
        # unload: the world keeps the last target (the MuJoCo servo holds it)
        send(port, frame(3, sb.LOAD_OR_UNLOAD_WRITE, b"\x00"))
        run_for(world, arm, 0.2)
        assert arm.servos.targets[2] == pytest.approx(math.radians(60.0))
        assert world.arm_joint_positions()["wrist"] == pytest.approx(math.radians(60.0), abs=0.03)


def test_the_slider_in_motor_mode_moves_the_battery_and_the_gy53_sees_it(world, arm):
    with serial.Serial(arm.ptys()["servo_bus"], 115200, timeout=0.5) as port, \
            serial.Serial(arm.ptys()["gy53"], 9600, timeout=0.3) as gy:
        send(port, frame(4, sb.OR_MOTOR_MODE_WRITE, bytes((1, 0)) + i16(1000)))
        run_for(world, arm, 0.5)  # 0.15 m/s for 0.5 s
        assert arm.servos.targets[4] == pytest.approx(0.075, abs=0.002)
        send(port, frame(4, sb.OR_MOTOR_MODE_WRITE, bytes((0, 0)) + i16(0)))  # servo mode holds
        run_for(world, arm, 1.0)
        slider = world.arm_joint_positions()["slider"]
        assert slider == pytest.approx(0.075, abs=0.005)
        assert pos_read(port, 4) == round(JM.pinion_units(slider))
        gy.write(gy53_command(0x15))  # query mode: one fresh frame per request
        time.sleep(0.05)
        gy.reset_input_buffer()
        ds = []
        for _ in range(10):
            gy.write(gy53_command(0x15))
            f = read_n(gy, 8)
            assert len(f) == 8 and f[:4] == b"\x5a\x5a\x15\x03" and sum(f[:7]) & 0xFF == f[7]
            ds.append((f[4] << 8) | f[5])
        assert statistics.mean(ds) == pytest.approx((slider + 0.20) * 1000, abs=4)


def test_silent_servos_stop_answering(world):
    arm = ArmDevices(world, {"silent_servos": [3], "echo": False}, seed=1)
    try:
        with serial.Serial(arm.ptys()["servo_bus"], 115200, timeout=0.2) as port:
            port.write(frame(3, sb.POS_READ))
            assert port.read(8) == b""  # no echo (echo off) and no reply
            port.write(frame(2, sb.POS_READ))
            assert len(read_n(port, 8)) == 8
    finally:
        arm.close()


@pytest.mark.parametrize("cfg,needle", [
    ({"bogus": 1}, "arm.bogus"),
    ({"echo": 1}, "arm.echo"),
    ({"reply_latency_ms": -1}, "arm.reply_latency_ms"),
    ({"slider_max_speed_mps": 0}, "arm.slider_max_speed_mps"),
    ({"servo_max_speed_dps": "fast"}, "arm.servo_max_speed_dps"),
    ({"gy53_garbage_prob": 2}, "arm.gy53_garbage_prob"),
    ({"gy53_mode": 4}, "arm.gy53_mode"),
    ({"silent_servos": [1, 300]}, "arm.silent_servos[1]"),
    ({"silent_servos": 3}, "arm.silent_servos"),
])
def test_bad_arm_tables_name_the_key(cfg, needle):
    with pytest.raises(ValueError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        check_config(cfg)
    with pytest.raises(ScenarioError, match=r"<t>: .*" + needle.replace("[", r"\[").replace("]", r"\]")):
        parse_scenario({"mission": {"kind": "hover"}, "arm": cfg}, "<t>")


def test_the_scenario_arm_table_defaults():
    s = parse_scenario({"mission": {"kind": "hover"}}, "<t>")
    assert s.arm == {"enabled": True, "echo": True, "reply_latency_ms": 1.0, "slider_max_speed_mps": 0.15,
                     "servo_max_speed_dps": 375.0, "gy53_garbage_prob": 0.0, "gy53_mode": 2, "silent_servos": []}
    s = parse_scenario({"mission": {"kind": "hover"}, "arm": {"gy53_mode": 3, "reply_latency_ms": 2}}, "<t>")
    assert s.arm["gy53_mode"] == 3 and s.arm["reply_latency_ms"] == 2.0


def test_the_stand_in_simulator_serves_the_ptys_and_steps_the_arm():
    from aerograsp_sitl.sim import Sim

    scenario = parse_scenario({"mission": {"kind": "hover"}, "arm": {"reply_latency_ms": 0.5}}, "<t>")
    sim = Sim(scenario, ("127.0.0.1", 0), ("127.0.0.1", 9), ("127.0.0.1", 9), camera_port=None)
    try:
        ptys = sim.endpoints()["ptys"]
        assert set(ptys) == {"servo_bus", "gy53"} and all(os.path.exists(p) for p in ptys.values())
        with serial.Serial(ptys["servo_bus"], 115200, timeout=0.5) as port:
            send(port, frame(3, sb.MOVE_TIME_WRITE, u16(250) + u16(0)))  # wrist -60°
            sim.run(duration_s=0.6)
            assert sim.arm.steps > 100
            wrist = sim.world.arm_joint_positions()["wrist"]
            assert wrist == pytest.approx(math.radians(-60.0), abs=0.05)
            assert pos_read(port, 3) == round(JM.wrist.units(wrist))
    finally:
        sim.close()
    off = Sim(parse_scenario({"mission": {"kind": "hover"}, "arm": {"enabled": False}}, "<t>"),
              ("127.0.0.1", 0), ("127.0.0.1", 9), ("127.0.0.1", 9), camera_port=None)
    try:
        assert off.endpoints()["ptys"] == {} and off.arm is None
    finally:
        off.close()


def test_the_daemon_config_gets_the_ptys_only_with_an_arm_table(tmp_path):
    import tomllib

    ptys = {"servo_bus": "/dev/pts/7", "gy53": "/dev/pts/8"}
    with_arm = tmp_path / "with.toml"
    with_arm.write_text('[arm]\nenabled = false\nbus_port = ""\ngy53_port = ""\ncontrol_hz = 20.0\n')
    cfg = tomllib.loads(harness.daemon_config(with_arm, 1, 2, tmp_path / "s", {"arm": {"enabled": True}}, ptys))
    assert cfg["arm"] == {"enabled": True, "bus_port": "/dev/pts/7", "gy53_port": "/dev/pts/8", "control_hz": 20.0}
    without = tmp_path / "without.toml"
    without.write_text('[log]\nlevel = "info"\n')
    cfg = tomllib.loads(harness.daemon_config(without, 1, 2, tmp_path / "s", None, ptys))
    assert "arm" not in cfg and cfg["log"]["level"] == "info"
    # no ptys (an external autopilot): the base config's ports stay
    cfg = tomllib.loads(harness.daemon_config(with_arm, 1, 2, tmp_path / "s", None, None))
    assert cfg["arm"]["bus_port"] == ""


def _loop(world, arm, stop: threading.Event, paced: bool, steps: list):
    """A simulator loop on its own thread: 250 Hz lockstep steps, paced to the wall clock or flat out."""
    dt = 2 * world.dt_s
    t0 = time.monotonic()
    sim0 = world.time_s
    while not stop.is_set():
        world.step(ZERO_MOTORS)
        world.step(ZERO_MOTORS)
        arm.step(world.time_s)
        steps[0] += 1
        if paced:
            ahead = (world.time_s - sim0) - (time.monotonic() - t0)
            if ahead > 0:
                time.sleep(min(ahead, dt))


@pytest.mark.parametrize("paced", [True, False], ids=["paced", "flat-out"])
def test_reply_latency_while_the_simulator_runs(world, arm, paced, capsys):
    stop = threading.Event()
    steps = [0]
    loop = threading.Thread(target=_loop, args=(world, arm, stop, paced, steps), daemon=True)
    loop.start()
    rtts = []
    try:
        with serial.Serial(arm.ptys()["servo_bus"], 115200, timeout=0.5) as port:
            req = frame(1, sb.POS_READ)
            for _ in range(60):
                t0 = time.monotonic()
                port.write(req)
                got = read_n(port, len(req) + 8)
                rtts.append((time.monotonic() - t0) * 1000.0)
                assert len(got) == 14 and got[:6] == req
                time.sleep(0.005)
    finally:
        stop.set()
        loop.join(5.0)
    rtts.sort()
    p50, p95, worst = rtts[len(rtts) // 2], rtts[int(len(rtts) * 0.95)], rtts[-1]
    with capsys.disabled():
        print(f"\n  servo pty round trip under a {'paced' if paced else 'flat-out'} sim loop "
              f"({steps[0]} steps): p50 {p50:.2f} ms, p95 {p95:.2f} ms, max {worst:.2f} ms "
              f"(reply latency set to 1.0 ms)")
    assert p50 >= 1.0  # the latency is waited out, never skipped
    # Answered on the request, not on a poll tick: the thread's idle wake is 100 ms, so a reply
    # that waited for it would have a median of ~50 ms or more. This checks that mechanism, not
    # speed: the figures above are the measurement (p50 1.35-1.7 ms, p95 3-10 ms under a cargo
    # build; p50 5.4 ms under heavy VM steal), and a speed bound here failed CI on a slow VM.
    assert p50 < 50.0
