"""The simulator process: MuJoCo vehicle + PX4 stand-in + sensors, in wall-clock time.

One loop, one thread: physics at 500 Hz (World.dt_s), the controller, IMU → EKF prediction and
commander at 250 Hz, the range finder and a baro into the EKF, the VIO stand-in sent as MAVLink
ODOMETRY (ENU/FLU) to the daemon's VIO port, the PX4 stand-in's MAVLink on its UDP port, and the
camera FrameServer (its own thread, rendering only while a client is connected), and the arm's
servo bus and GY-53 on ptys (``arm_devices``; their threads answer, the loop steps them). Physics is stepped
to catch up with the wall clock; the real-time factor (simulated over wall time) is measured and,
when the loop falls behind for good, it says so instead of pretending.

Run it with `python -m aerograsp_sitl.sim` (what `sitl/run-sim` does). On start it prints one JSON
line `{"event": "ready", ...}` with its endpoints; on SIGINT/SIGTERM it stops cleanly and prints
`{"event": "stopped", ...}` with its statistics.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import sys
import time

import numpy as np

from .px4.autopilot import Autopilot
from .px4.link import UdpLink, parse_udp_address
from .scenario import AIRFRAME_PARAMS, Scenario, ScenarioError, load_scenario, default_scenario
from .vio_out import VioOut

CONTROL_DECIMATION = 2  # 500 Hz physics → 250 Hz controller / IMU / commander
BARO_PERIOD_S = 0.02
TRUTH_LOG_PERIOD_S = 0.02
MAX_CATCHUP_STEPS = 100  # more than this behind (0.2 s) and the loop gives the time up


def vio_stand_in(scenario: Scenario):
    """The scenario's VIO stand-in (its frame, delay, jitter, noise, drift, outliers, resets)."""
    from .sensors import VioStandIn

    v = scenario.vio
    return VioStandIn(rate_hz=v["rate_hz"], latency_s=v["latency_ms"] / 1000.0, noise_m=v["noise_m"],
                      drift_mps=v["drift_mps"], reset_prob=v["reset_prob"], seed=scenario.seed,
                      frame_origin_ned_m=v["frame_origin_ned_m"], frame_yaw_deg=v["frame_yaw_deg"],
                      jitter_ms=v["jitter_ms"], outlier_prob=v["outlier_prob"])


class Sim:
    def __init__(self, scenario: Scenario, mavlink_listen=("127.0.0.1", 14580),
                 mavlink_remote=("127.0.0.1", 14540), vio_remote=("127.0.0.1", 14600),
                 camera_port: int | None = 5600, truth_log: str | None = None):
        from .world import World  # the vehicle author's MuJoCo world
        from .controller import ControlState, MulticopterController, TrajectorySetpoint

        self.scenario = scenario
        self._ControlState, self._TrajectorySetpoint = ControlState, TrajectorySetpoint
        self.world = World(scenario.vehicle, scenario.seed)
        self.controller = MulticopterController(dict(scenario.controller))
        # the stand-in's airframe, then the scenario's parameters on top
        self.ap = Autopilot({**AIRFRAME_PARAMS, **scenario.params})
        self.link = UdpLink(mavlink_listen, mavlink_remote, proto_ver=int(self.ap.params.get("MAV_PROTO_VER")))
        v = scenario.vio
        self.vio = vio_stand_in(scenario)
        self.vio_remote = vio_remote
        self.vio_out = VioOut(vio_remote, v["noise_m"], scenario.vio_blocked)
        from .camera import start_frame_server
        self.camera, self.camera_port = start_frame_server(self.world, scenario.camera_rate_hz, camera_port)
        self.arm = None
        if scenario.arm.get("enabled", True):
            from .arm_devices import ArmDevices  # the servo bus and the GY-53 on ptys
            self.arm = ArmDevices(self.world, scenario.arm, scenario.seed)
        self.truth_log = open(truth_log, "w") if truth_log else None
        self.rng = np.random.default_rng(scenario.seed + 2)
        self.baro_drift_m = 0.0
        self.motor_cmd = np.zeros(6)
        self.step_index = 0
        self.last_range_stamp = None
        self.next_baro_s = 0.0
        self.next_log_s = 0.0
        self.was_armed = False
        self.max_lag_s = 0.0
        self.lost_time_s = 0.0
        self.stop = False
        self.wall_start = None
        self.max_tilt_deg = 0.0
        self.crashed = False

    # ---- endpoints ----------------------------------------------------------------------------
    def endpoints(self) -> dict:
        host, port = self.link.local_address
        return {
            "mavlink": {"listen": f"{host}:{port}", "remote": f"{self.link.remote[0]}:{self.link.remote[1]}"},
            "vio": f"{self.vio_remote[0]}:{self.vio_remote[1]}",
            "camera": f"127.0.0.1:{self.camera_port}" if self.camera_port is not None else None,
            "ptys": self.arm.ptys() if self.arm is not None else {},
        }

    # ---- one physics step -----------------------------------------------------------------------
    def _physics_step(self) -> None:
        w = self.world
        t = w.time_s
        if self.step_index % CONTROL_DECIMATION == 0:
            gyro, accel = w.imu()
            truth = w.truth()
            self.ap.on_imu(t, accel, gyro, truth.q_body_to_ned)
            rf = getattr(w, "rangefinder", None)
            stamp = rf.latest_stamp_s if rf is not None else t
            if stamp is not None and stamp != self.last_range_stamp:
                self.last_range_stamp = stamp
                self.ap.on_range(t, w.range_m())
            if t >= self.next_baro_s:
                self.next_baro_s = t + BARO_PERIOD_S
                self.baro_drift_m += 0.002 * math.sqrt(BARO_PERIOD_S) * self.rng.standard_normal()
                self.ap.on_baro(t, -truth.p_ned[2] + self.baro_drift_m + 0.05 * self.rng.standard_normal())
            sp, armed, landed = self.ap.control(t, float(np.mean(self.motor_cmd)))
            if armed and not self.was_armed:
                self.controller.reset()
            self.was_armed = armed
            ekf = self.ap.ekf
            est = self._ControlState(ekf.p.copy(), ekf.v.copy(), np.asarray(truth.q_body_to_ned, float),
                                     np.asarray(gyro, float))
            if sp is None:
                tsp = self._TrajectorySetpoint(np.full(3, math.nan), np.full(3, math.nan), np.full(3, math.nan),
                                               math.nan, math.nan)
            else:
                tsp = self._TrajectorySetpoint(sp.pos_ned, sp.vel_ned, sp.acc_ned, sp.yaw_rad, sp.yaw_rate)
            self.motor_cmd = np.asarray(self.controller.update(w.dt_s * CONTROL_DECIMATION, est, tsp, armed, landed),
                                        float)
            self._vio(t, truth)
            if self.arm is not None:
                self.arm.step(t)
            self._judge(truth)
            if self.truth_log and t >= self.next_log_s:
                self.next_log_s = t + TRUTH_LOG_PERIOD_S
                self._log(t, truth, armed)
        w.step(self.motor_cmd)
        self.step_index += 1

    def _vio(self, t: float, truth) -> None:
        self.vio_out.send(self.vio.update(t, truth))

    def _judge(self, truth) -> None:
        tilt = math.degrees(float(truth.tilt_rad))
        if tilt > self.max_tilt_deg:
            self.max_tilt_deg = tilt
        if truth.crashed:
            self.crashed = True

    def _log(self, t: float, truth, armed: bool) -> None:
        c = self.ap.commander
        main, sub = c.custom_mode()
        rec = {
            "t": round(t, 4), "wall": round(time.time(), 4),
            "p": [round(float(x), 4) for x in truth.p_ned], "v": [round(float(x), 4) for x in truth.v_ned],
            "est": [round(float(x), 4) for x in self.ap.ekf.p],
            "est_v": [round(float(x), 4) for x in self.ap.ekf.v],
            "range_m": None if self.ap.range_m is None else round(float(self.ap.range_m), 4),
            "tilt_deg": round(math.degrees(float(truth.tilt_rad)), 3), "on_ground": bool(truth.on_ground),
            "crashed": bool(truth.crashed), "armed": armed, "mode": [main, sub],
            "failsafe": c.failsafe, "landed": c.landed, "xy_valid": self.ap.ekf.xy_valid(t),
        }
        # the bottle and the gripper (world.grasp_state): what the grasp mission is judged by
        rec["grasp"] = self.world.grasp_state()
        self.truth_log.write(json.dumps(rec) + "\n")

    # ---- MAVLink I/O ----------------------------------------------------------------------------
    def _io(self) -> None:
        t = self.world.time_s
        for msg in self.link.receive():
            self.ap.handle(msg, t)
            if self.ap.reboot_requested:
                self.ap.reboot_requested = False
                # the ACK went out before the reboot; a restarted PX4 forgets its partner
                for m in self.ap.out:
                    if m.get_type() == "COMMAND_ACK":
                        self.link.send(m)
                self.ap.out = []
                self.link.reset_partner()
        for msg in self.ap.poll(t):
            self.link.send(msg)

    # ---- the loop ------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> dict:
        dt = self.world.dt_s
        self.wall_start = time.monotonic()
        sim_start = self.world.time_s
        anchor_wall = self.wall_start
        anchor_sim = sim_start
        while not self.stop:
            now = time.monotonic()
            target = anchor_sim + (now - anchor_wall)
            steps = 0
            while self.world.time_s + dt * 0.5 <= target and steps < MAX_CATCHUP_STEPS:
                self._physics_step()
                steps += 1
                if steps % 10 == 0:
                    self._io()
            lag = target - self.world.time_s
            self.max_lag_s = max(self.max_lag_s, lag)
            if lag > MAX_CATCHUP_STEPS * dt:
                # cannot keep up: give the time up, count it, and say so in the statistics
                self.lost_time_s += lag
                anchor_wall = time.monotonic()
                anchor_sim = self.world.time_s
            self._io()
            if self.camera is not None:
                self.camera.maybe_render(self.world.time_s)
            if duration_s is not None and self.world.time_s - sim_start >= duration_s:
                break
            wait = anchor_sim + (time.monotonic() - anchor_wall)
            wait = (self.world.time_s + dt) - wait
            if wait > 0:
                select.select([self.link.sock], [], [], wait)
        return self.stats()

    def stats(self) -> dict:
        wall = time.monotonic() - self.wall_start if self.wall_start else 0.0
        sim = self.world.time_s
        return {
            "sim_time_s": round(sim, 3), "wall_time_s": round(wall, 3),
            "realtime_factor": round(sim / wall, 3) if wall > 0 else None,
            "max_lag_ms": round(self.max_lag_s * 1000, 1), "lost_time_s": round(self.lost_time_s, 3),
            "vio_sent": self.vio_out.sent, "ev_received": self.ap.ev_received, "ev_fused": self.ap.ev_fused,
            "max_tilt_deg": round(self.max_tilt_deg, 2), "crashed": self.crashed,
            "partner": f"{self.link.partner[0]}:{self.link.partner[1]}" if self.link.partner else None,
        }

    def close(self) -> None:
        if self.camera is not None and hasattr(self.camera, "close"):
            self.camera.close()
        if self.arm is not None:
            self.arm.close()
        self.link.close()
        self.vio_out.close()
        if self.truth_log:
            self.truth_log.close()
        self.world.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="run-sim", description="the MuJoCo world with real PX4 SITL in the loop, "
                                 "or the PX4 stand-in (see sitl/README.md)")
    ap.add_argument("scenario", nargs="?", help="scenario TOML (default: built-in hover)")
    ap.add_argument("--autopilot", choices=("px4", "standin"),
                    help="real PX4 SITL firmware or the Python stand-in (default: the scenario's, px4)")
    ap.add_argument("--log-dir", help="PX4's working directory and logs go here (px4 only; default: a new "
                    "folder under /tmp)")
    ap.add_argument("--px4-instance", type=int, help="PX4 instance N (ports 4560+N, 14580+N, ...; default: "
                    "the lowest free one)")
    ap.add_argument("--mavlink-listen", default="127.0.0.1:14580", help="UDP address PX4 listens on (stand-in)")
    ap.add_argument("--mavlink-remote", default="127.0.0.1:14540", help="UDP address PX4 sends to first (stand-in)")
    ap.add_argument("--vio", default="127.0.0.1:14600", help="UDP address the VIO ODOMETRY goes to")
    ap.add_argument("--camera-port", type=int, default=5600, help="TCP port of the RGB-D frame server")
    ap.add_argument("--no-camera", action="store_true", help="do not start the frame server")
    ap.add_argument("--truth-log", help="write ground truth as JSON lines (50 Hz) to this file")
    ap.add_argument("--duration", type=float, help="stop after this many simulated seconds")
    args = ap.parse_args(argv)
    try:
        scenario = load_scenario(args.scenario) if args.scenario else default_scenario()
        listen = parse_udp_address(args.mavlink_listen)
        remote = parse_udp_address(args.mavlink_remote)
        vio = parse_udp_address(args.vio)
    except (ScenarioError, ValueError, OSError) as e:
        print(f"run-sim: {e}", file=sys.stderr)
        return 2
    autopilot = args.autopilot or scenario.autopilot
    camera = None if args.no_camera else args.camera_port
    try:
        if autopilot == "px4":
            import tempfile

            from .hil import HilError
            from .hil_sim import Px4Sim
            from .px4_sitl import Px4Error

            log_dir = args.log_dir or tempfile.mkdtemp(prefix="aerograsp-px4-")
            try:
                sim = Px4Sim(scenario, log_dir, vio, camera, args.truth_log, args.px4_instance)
            except (Px4Error, HilError, ValueError) as e:
                print(f"run-sim: {e}", file=sys.stderr)
                return 2
        else:
            sim = Sim(scenario, listen, remote, vio, camera, args.truth_log)
    except OSError as e:
        print(f"run-sim: cannot open an endpoint: {e}", file=sys.stderr)
        return 2

    def _stop(signum, frame):
        sim.stop = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    if autopilot == "px4":
        try:
            sim.start_px4()
        except (Px4Error, HilError) as e:
            sim.close()
            print(json.dumps({"event": "failed", "reason": str(e)}), flush=True)
            print(f"run-sim: {e}", file=sys.stderr)
            return 2
    ep = sim.endpoints()
    print(json.dumps({"event": "ready", "pid": os.getpid(), **ep}), flush=True)
    if autopilot == "px4":
        print(f"run-sim: scenario {scenario.name} (seed {scenario.seed}), real PX4 SITL instance {ep['px4_instance']}\n"
              f"  MAVLink, PX4 offboard link:  udp {ep['mavlink']['listen']} -> {ep['mavlink']['remote']} "
              f"(the daemon's link.address udpin:0.0.0.0:{ep['mavlink']['remote'].rsplit(':', 1)[1]}, "
              f"sysid {ep['sysid']})\n"
              f"  MAVLink, PX4 GCS link:       udp {ep['gcs']} (mavproxy.py --master udpout:{ep['gcs']}, "
              f"or QGroundControl on 14550)\n"
              f"  VIO ODOMETRY (ENU/FLU) to:   udp {ep['vio']}\n"
              f"  camera frames (AGF1):        tcp {ep['camera'] or 'off'}\n"
              f"  PX4 log, ULog:               {ep['px4_log']}, {ep['px4_work_dir']}/log/\n"
              f"  ptys:                        {ep['ptys'] or 'none'}\n"
              f"  Ctrl-C stops.", file=sys.stderr, flush=True)
    else:
        print(f"run-sim: scenario {scenario.name} (seed {scenario.seed}), PX4 stand-in\n"
              f"  MAVLink (PX4 offboard port): listening on udp {ep['mavlink']['listen']}, "
              f"sending to {ep['mavlink']['remote']} until a partner speaks\n"
              f"  VIO ODOMETRY (ENU/FLU) to:   udp {ep['vio']}\n"
              f"  camera frames (AGF1):        tcp {ep['camera'] or 'off'}\n"
              f"  ptys:                        {ep['ptys'] or 'none'}\n"
              f"  Ctrl-C stops.", file=sys.stderr, flush=True)
    try:
        stats = sim.run(args.duration)
    finally:
        sim.close()
    if autopilot == "px4":
        stats["ulog"] = stats.get("ulog") or (str(sim.px4.ulog()) if sim.px4.ulog() else None)
    print(json.dumps({"event": "stopped", **stats}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
