"""The daemon's arm task against the simulated arm: `aerograsp arm move` (the Rust LX driver,
the arm controller with its CoG compensation, the GY-53 reader) on the two ptys of ArmDevices,
which drive the MuJoCo joints, on the vehicle standing on the ground. Real peers all the way:
real ptys, the real binary, MuJoCo physics; no PX4 needed (the arm task does not fly).
"""

from __future__ import annotations

import json
import math
import subprocess
import threading
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from aerograsp_sitl import harness
from aerograsp_sitl.arm_devices import ArmDevices
from aerograsp_sitl.world import World

REPO = Path(__file__).resolve().parents[2]


class ArmBench:
    """The vehicle on a test stand (held 1 m up, level, so the arm clears the floor) with its arm
    devices, stepped at real time on a thread."""

    def __init__(self, arm_cfg: dict | None = None, seed: int = 3):
        self.world = World({}, seed)
        m = self.world.model
        self._qadr = m.jnt_qposadr[m.joint("uam_free").id]
        self._vadr = m.jnt_dofadr[m.joint("uam_free").id]
        self._hold()
        self.arm = ArmDevices(self.world, {"enabled": True, **(arm_cfg or {})}, seed)
        self.stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.lock = threading.Lock()
        self.thread.start()

    def _hold(self):
        d = self.world.data
        d.qpos[self._qadr:self._qadr + 7] = [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
        d.qvel[self._vadr:self._vadr + 6] = 0.0

    def _run(self):
        w = self.world
        t_wall0, t_sim0 = time.monotonic(), w.time_s
        while not self.stop:
            with self.lock:
                for _ in range(2):
                    w.step(np.zeros(6))
                    self._hold()
                self.arm.step(w.time_s)
            ahead = (w.time_s - t_sim0) - (time.monotonic() - t_wall0)
            if ahead > 0:
                time.sleep(ahead)

    def joints(self) -> dict:
        with self.lock:
            return self.world.arm_joint_positions()

    def close(self):
        self.stop = True
        self.thread.join(timeout=5)
        self.arm.close()
        self.world.close()


@pytest.fixture
def bench():
    benches = []

    def make(**kw):
        b = ArmBench(**kw)
        benches.append(b)
        return b

    yield make
    for b in benches:
        b.close()


def write_config(tmp_path: Path, bench: ArmBench, **arm) -> Path:
    base = tomllib.loads((REPO / "config.toml").read_text())
    ptys = bench.arm.ptys()
    overrides = {"arm": {"enabled": True, "bus_port": ptys["servo_bus"], "gy53_port": ptys["gy53"], **arm}}
    for table, kv in overrides.items():
        base[table].update(kv)
    path = tmp_path / "config.toml"
    path.write_text(harness.dump_toml(base))
    return path


def arm_cmd(daemon_bin, cfg: Path, *args, timeout_s: float = 40.0):
    return subprocess.run([str(daemon_bin), "arm", "--config", str(cfg), *args], capture_output=True,
                          text=True, timeout=timeout_s)


def ik(x, y, l1=0.23, l2=0.20):
    c2 = (x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    q2 = math.acos(c2)
    return math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2)), q2


def test_move_reaches_the_point_and_the_dcs_moves_the_battery(daemon_bin, tmp_path, bench):
    b = bench()
    cfg = write_config(tmp_path, b)
    r = arm_cmd(daemon_bin, cfg, "move", "grasp", "--wrist-deg", "45", "--settle-s", "2")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    q1, q2 = ik(0.32, 0.18)
    j = b.joints()
    # the MuJoCo joints are where the IK put them (the joint loop takes out the sag)
    assert abs(j["shoulder"] - q1) < math.radians(2.0), (j, q1)
    assert abs(j["elbow"] - q2) < math.radians(2.0), (j, q2)
    assert abs(j["wrist"] - math.radians(45)) < math.radians(2.0), j
    # the battery went back by what the CoG model asks, and MuJoCo's CoG is near the centre again
    target = report["battery_target_m"]
    assert target < -0.05, report
    assert abs(j["slider"] - target) < 0.02, (j["slider"], target)
    with b.lock:
        cog_x = float(b.world.cog_frd_m()[0])
    assert abs(cog_x) < 0.004, f"CoG {cog_x * 100:.2f} cm off centre with the DCS on"
    assert report["faults"] == [] and report["bus_faults"] == [], report
    assert report["gy53_frames"] > 5


def test_dcs_off_leaves_the_battery_and_the_cog_moves(daemon_bin, tmp_path, bench):
    b = bench()
    cfg = write_config(tmp_path, b, dcs=False)
    r = arm_cmd(daemon_bin, cfg, "move", "grasp", "--settle-s", "0.5")
    assert r.returncode == 0, r.stderr
    j = b.joints()
    assert abs(j["slider"]) < 0.003, j
    with b.lock:
        cog_x = float(b.world.cog_frd_m()[0])
    assert cog_x > 0.01, f"the arm forward moves the CoG forward without the DCS ({cog_x * 100:.2f} cm)"


def test_the_compensation_model_agrees_with_mujoco(daemon_bin, tmp_path, bench):
    """The daemon's masses and transforms against MuJoCo's subtree CoG: battery at the target the
    daemon computes → MuJoCo's CoG where it was at the hold pose."""
    b = bench()
    cfg = write_config(tmp_path, b)
    with b.lock:
        cog_hold = float(b.world.cog_frd_m()[0])
    for shoulder_deg, elbow_deg in [(0.0, 60.0), (20.0, 90.0), (-20.0, 100.0)]:
        r = arm_cmd(daemon_bin, cfg, "cog", str(shoulder_deg), str(elbow_deg))
        assert r.returncode == 0, r.stderr
        target = json.loads(r.stdout)["battery_target_m"]
        w = World({}, 1)
        m, d = w.model, w.data
        import mujoco
        for name, v in (("shoulder", math.radians(shoulder_deg)), ("elbow", math.radians(elbow_deg)),
                        ("slider", target)):
            d.qpos[m.jnt_qposadr[m.joint(name).id]] = v
        mujoco.mj_forward(m, d)
        cog = float(w.cog_frd_m()[0])
        w.close()
        assert abs(cog - cog_hold) < 0.002, (shoulder_deg, elbow_deg, cog, cog_hold)


def test_a_silent_servo_is_a_fault_naming_it(daemon_bin, tmp_path, bench):
    b = bench(arm_cfg={"silent_servos": [2]})
    cfg = write_config(tmp_path, b)
    r = arm_cmd(daemon_bin, cfg, "move", "grasp", "--timeout-s", "5")
    assert r.returncode == 1
    assert "servo 2" in r.stderr or "servo 2" in r.stdout, (r.stdout, r.stderr)


def test_an_unreachable_point_moves_nothing(daemon_bin, tmp_path, bench):
    b = bench()
    cfg = write_config(tmp_path, b)
    before = b.joints()
    r = arm_cmd(daemon_bin, cfg, "move", "0.6", "0.0", "--timeout-s", "5")
    assert r.returncode == 1
    assert "out of reach" in r.stderr, r.stderr
    after = b.joints()
    for k in ("shoulder", "elbow", "slider"):
        assert abs(after[k] - before[k]) < math.radians(1.0), (k, before, after)


def test_a_grasp_point_in_strong_flow_is_refused_at_start_up(daemon_bin, tmp_path):
    base = (REPO / "config.toml").read_text().replace("grasp_point_m = [0.32, 0.18]", "grasp_point_m = [0.15, 0.25]")
    cfg = tmp_path / "config.toml"
    cfg.write_text(base)
    r = subprocess.run([str(daemon_bin), "check-config", str(cfg)], capture_output=True, text=True, timeout=20)
    assert r.returncode == 1
    assert "arm.grasp_point_m" in r.stderr and "strong downwash" in r.stderr, r.stderr


def test_gy53_garbage_is_resynced_and_counted(daemon_bin, tmp_path, bench):
    b = bench(arm_cfg={"gy53_garbage_prob": 0.3, "gy53_mode": 3})
    cfg = write_config(tmp_path, b)
    r = arm_cmd(daemon_bin, cfg, "move", "drop", "--settle-s", "1")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["gy53_skipped_bytes"] > 0 and report["gy53_frames"] > 10, report
    assert abs(b.joints()["slider"] - report["battery_target_m"]) < 0.02, report


def _close_later(delay_s: float, close):
    t = threading.Timer(delay_s, close)
    t.daemon = True
    t.start()
    return t


def test_a_dead_gy53_stops_the_slider_and_fails_the_move(daemon_bin, tmp_path, bench):
    b = bench()
    cfg = write_config(tmp_path, b)
    # the sensor dies while the arm goes out: the slider must stop where it is, the move fail
    _close_later(1.5, b.arm.gy53_pty.close)
    r = arm_cmd(daemon_bin, cfg, "move", "grasp", "--timeout-s", "15")
    assert r.returncode == 1, r.stdout
    assert "gy53" in r.stderr, r.stderr
    # (the MuJoCo slider settles on its last target within ~0.3 s: kv/kp of its actuator is 83 ms)
    time.sleep(0.3)
    s0 = b.joints()["slider"]
    time.sleep(0.5)
    assert abs(b.joints()["slider"] - s0) < 0.001, "the slider kept moving without its sensor"


def test_a_vanished_servo_port_is_a_fault_not_a_crash(daemon_bin, tmp_path, bench):
    b = bench()
    cfg = write_config(tmp_path, b)
    _close_later(1.0, b.arm.servo_pty.close)
    r = arm_cmd(daemon_bin, cfg, "move", "grasp", "--timeout-s", "10")
    assert r.returncode == 1
    assert "panicked" not in r.stderr, r.stderr
    assert "servo" in r.stderr, r.stderr
