"""The simulator with real PX4 in the loop: MuJoCo is PX4's simulator through simulator_mavlink.

One loop, one thread, in lockstep with PX4 and paced to the wall clock (the daemon and the VIO live
on it): two physics steps (500 Hz), then one IMU step — HIL_SENSOR at 250 Hz (accel, gyro; mag at
100 Hz, baro at 50 Hz; ``hil.py``), DISTANCE_SENSOR when the rangefinder has a new reading — and
PX4's HIL_ACTUATOR_CONTROLS drive the six motors (PX4's hexa-X order, world.py). PX4's clock is the
simulation's (HIL_SENSOR ``time_usec``), so its ULog timestamps are simulated seconds, the same
clock as the truth log. The arm's servo bus and GY-53 (``arm_devices``) live on ptys, their
threads answering the daemon, stepped here once per lockstep step. The VIO stand-in (its own frame, delay with jitter, noise, drift, outliers,
resets) goes to the daemon's VIO port, never to PX4: the daemon's conversions are what real EKF2
fuses. The camera FrameServer renders on its own thread.

If the loop cannot keep up, the simulation slows down with it (lockstep cannot skip time); the
real-time factor says so, and the judge refuses to judge a run below its minimum.

PX4 itself is a child process (``px4_sitl.Px4Process``): instance N with free ports, a fresh
working directory under the log directory, the ULog kept there. PX4 dying ends the run with the
reason (its exit status and the last lines of its log) — except where the scenario kills it on
purpose (``[faults] px4_restarts``): a power cut (SIGKILL), the world running on with the motors
stopped and no lockstep, PX4 started again in the same working directory (its saved parameters
and the scenario's) after ``down_s``, and lockstep resumed once it connects again.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import numpy as np

from .hil import HilError, HilSensors, HilServer, motor_commands
from .px4_sitl import Px4Error, Px4Process, pick_instance, ports
from .scenario import Scenario
from .sim import TRUTH_LOG_PERIOD_S, vio_stand_in
from .vio_out import VioOut

PHYSICS_PER_IMU = 2  # 500 Hz physics → 250 Hz IMU / lockstep step
PX4_CONNECT_TIMEOUT_S = 60.0  # AEROGRASP_PX4_CONNECT_TIMEOUT_S overrides (tests of a PX4 that never connects)
ACTUATOR_WAIT_S = 1.0  # wall time PX4 may take for one lockstep answer before we call it stalled
STALL_LIMIT_S = 10.0  # this long without any answer: PX4 is hung, the run ends
# Behind the wall clock by more than this, the simulator gives the rest up instead of running
# faster than real time to make it good: the daemon lives on the wall clock, and a world that
# sprints (the CI flight that fell 7 s behind and then ran at ~1.5x) is one its controllers never
# see on a vehicle. Short hiccups (a GC pause, one slow frame) are still made up.
MAX_CATCH_UP_S = 0.1


class Px4Sim:
    def __init__(self, scenario: Scenario, work_dir, vio_remote=("127.0.0.1", 14600),
                 camera_port: int | None = 5600, truth_log: str | None = None, instance: int | None = None):
        from .world import World

        self.scenario = scenario
        self.work_dir = Path(work_dir)
        self.lock = pick_instance(instance)
        self.instance = self.lock.instance
        self.ports = ports(self.instance)
        self.world = World(scenario.vehicle, scenario.seed)
        bias = scenario.vehicle.get("imu_accel_bias_mps2", (0.03, -0.02, 0.04))
        if not (isinstance(bias, (list, tuple)) and len(bias) == 3
                and all(isinstance(b, (int, float)) and not isinstance(b, bool) for b in bias)):
            raise ValueError(f"scenario: vehicle.imu_accel_bias_mps2 must be 3 numbers, got {bias!r}")
        self.sensors = HilSensors(scenario.seed, accel_bias_mps2=bias)
        self.vio = vio_stand_in(scenario)
        self.vio_remote = vio_remote
        self.vio_out = VioOut(vio_remote, scenario.vio["noise_m"], scenario.vio_blocked, sysid=self.instance + 1)
        self.hil = HilServer(self.ports["simulator_tcp"])
        self.px4 = Px4Process(self.instance, self.work_dir / "px4", scenario.params)
        from .camera import start_frame_server
        self.camera, self.camera_port = start_frame_server(self.world, scenario.camera_rate_hz, camera_port)
        self.arm = None
        if scenario.arm.get("enabled", True):
            from .arm_devices import ArmDevices  # the servo bus and the GY-53 on ptys
            self.arm = ArmDevices(self.world, scenario.arm, scenario.seed, link_dir=self.work_dir)
        self.truth_log = open(truth_log, "w") if truth_log else None
        self.motor_cmd = np.zeros(6)
        self.armed = False
        self.stop = False
        self.end_reason: str | None = None
        self.wall_start = None
        self.max_tilt_deg = 0.0
        self.crashed = False
        self.next_log_s = 0.0
        self.stalls = 0
        self.max_answer_wait_ms = 0.0
        # wall time given up behind real time (MAX_CATCH_UP_S) and in how many spells
        self.lost_time_s = 0.0
        self.lost_time_spells = 0
        # the scenario's PX4 power cuts, sim time [(at_s, down_s)], and what each did
        self.restarts_due = sorted(scenario.faults.get("px4_restarts", []))
        self.restarts: list[dict] = []
        self.restart: dict | None = None  # the one in progress

    def endpoints(self) -> dict:
        p = self.ports
        return {
            "autopilot": "px4",
            "px4_instance": self.instance,
            "sysid": self.instance + 1,
            "mavlink": {"listen": f"127.0.0.1:{p['offboard_local_udp']}",
                        "remote": f"127.0.0.1:{p['offboard_remote_udp']}"},
            "gcs": f"127.0.0.1:{p['gcs_udp']}",
            "simulator_tcp": f"127.0.0.1:{p['simulator_tcp']}",
            "vio": f"{self.vio_remote[0]}:{self.vio_remote[1]}",
            "camera": f"127.0.0.1:{self.camera_port}" if self.camera_port is not None else None,
            "px4_pid": self.px4.proc.pid if self.px4.proc else None,
            "px4_log": str(self.px4.log_path),
            "px4_work_dir": str(self.px4.work_dir),
            "vio_frame": {"origin_ned_m": list(self.scenario.vio["frame_origin_ned_m"]),
                          "yaw_deg": self.scenario.vio["frame_yaw_deg"]},
            "ptys": self.arm.ptys() if self.arm is not None else {},
        }

    def start_px4(self) -> None:
        """Start PX4 and wait for its simulator_mavlink to connect (HilError/Px4Error on failure)."""
        self.px4.start()
        try:
            timeout = float(os.environ.get("AEROGRASP_PX4_CONNECT_TIMEOUT_S", PX4_CONNECT_TIMEOUT_S))
            self.hil.accept(timeout, alive=self.px4.alive)
        except HilError as e:
            raise HilError(f"{e}; PX4 log {self.px4.log_path}:\n{self.px4.log_tail()}") from None

    # ---- one lockstep step ----------------------------------------------------------------------
    def _step(self) -> None:
        w = self.world
        for _ in range(PHYSICS_PER_IMU):
            w.step(self.motor_cmd)
        t = w.time_s
        gyro, accel = w.imu()
        truth = w.truth()
        rf = w.rangefinder
        # MuJoCo computes sensordata in the forward pass *before* integrating, so after
        # mj_step the IMU reading is of the state one physics step ago: stamp it then (PX4's
        # clock is this stamp). Stamped at world time it made EKF2's velocity 2 ms late.
        t_imu = t - w.dt_s
        msgs = self.sensors.step(t_imu, gyro, accel, truth.q_body_to_ned, truth.p_ned, w.range_m(),
                                 rf.latest_stamp_s)
        answered = self.hil.actuator_messages
        # lockstep only once PX4 has answered on this connection (a rebooting PX4 has not yet)
        in_lockstep = self.hil.answers_this_connection > 0
        for m in msgs:
            self.hil.send(m)
        self.vio_out.send(self.vio.update(t, truth))
        if self.arm is not None:
            self.arm.step(t)
        tilt = math.degrees(float(truth.tilt_rad))
        self.max_tilt_deg = max(self.max_tilt_deg, tilt)
        self.crashed = self.crashed or bool(truth.crashed)
        if in_lockstep:
            t0 = time.monotonic()
            if not self.hil.wait_actuators(answered, ACTUATOR_WAIT_S):
                self.stalls += 1
            self.max_answer_wait_ms = max(self.max_answer_wait_ms, (time.monotonic() - t0) * 1000)
        else:
            self.hil.poll(0.0)
        act = self.hil.last_actuator
        if act is not None:
            self.motor_cmd = motor_commands(act)
            self.armed = bool(act.mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
        if self.truth_log and t >= self.next_log_s:
            self.next_log_s = t + TRUTH_LOG_PERIOD_S
            self._log(t, truth)

    def _log(self, t: float, truth) -> None:
        vio_p = self.vio.world_to_vio_enu(np.array((truth.p_ned[1], truth.p_ned[0], -truth.p_ned[2])))
        # what the VIO believes (its drift and reset jumps, without the white noise)
        vio_d = vio_p + self.vio.drift_enu
        rec = {
            "t": round(t, 4), "wall": round(time.time(), 4),
            "p": [round(float(x), 4) for x in truth.p_ned], "v": [round(float(x), 4) for x in truth.v_ned],
            # the truth in the VIO's frame as NED (x = VIO north-ish = ENU y): PX4's local frame
            "p_vio_ned": [round(float(vio_p[1]), 4), round(float(vio_p[0]), 4), round(float(-vio_p[2]), 4)],
            "p_vio_drifted_ned": [round(float(vio_d[1]), 4), round(float(vio_d[0]), 4), round(float(-vio_d[2]), 4)],
            "range_m": None if self.world.range_m() is None else round(float(self.world.range_m()), 4),
            "tilt_deg": round(math.degrees(float(truth.tilt_rad)), 3), "on_ground": bool(truth.on_ground),
            "crashed": bool(truth.crashed), "armed": self.armed,
            "motors": [round(float(u), 3) for u in self.motor_cmd],
        }
        if self.arm is not None:
            # the arm as MuJoCo has it (rad, m) and the whole vehicle's CoG offset along body x:
            # what the DCS is judged by
            j = self.world.arm_joint_positions()
            rec["arm"] = [round(j["shoulder"], 4), round(j["elbow"], 4), round(j["wrist"], 4)]
            rec["slider_m"] = round(j["slider"], 4)
            rec["cog_x_cm"] = round(float(self.world.cog_frd_m()[0]) * 100, 3)
        # the bottle and the gripper (world.grasp_state): what the grasp mission is judged by
        rec["grasp"] = self.world.grasp_state()
        self.truth_log.write(json.dumps(rec) + "\n")

    # ---- the loop ------------------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> dict:
        dt_step = self.world.dt_s * PHYSICS_PER_IMU
        self.wall_start = time.monotonic()
        sim_start = self.world.time_s
        last_answer_wall = time.monotonic()
        last_answers = 0
        was_dropping = False
        while not self.stop:
            self._px4_power()
            if self.end_reason:
                break
            self._step()
            if self.camera is not None:
                self.camera.maybe_render(self.world.time_s)
            now = time.monotonic()
            if self.hil.actuator_messages != last_answers:
                last_answers = self.hil.actuator_messages
                last_answer_wall = now
            if self.restart is not None:
                # PX4 is off or booting on purpose: the stall clock starts at its new connection
                last_answer_wall = now
            if not self.px4.alive() and self.restart is None:
                self.end_reason = (f"PX4 exited (status {self.px4.returncode()}) at t={self.world.time_s:.2f} s; "
                                   f"last lines of {self.px4.log_path}:\n{self.px4.log_tail()}")
                break
            if self.hil.closed_by_px4:
                self.end_reason = f"PX4 closed the simulator link at t={self.world.time_s:.2f} s"
                break
            if last_answers > 0 and now - last_answer_wall > STALL_LIMIT_S:
                self.end_reason = (f"PX4 stopped answering HIL_SENSOR for {STALL_LIMIT_S:.0f} s "
                                   f"(lockstep stalled at t={self.world.time_s:.2f} s)")
                break
            if duration_s is not None and self.world.time_s - sim_start >= duration_s:
                break
            # pace to the wall clock: never ahead of it, and never more than MAX_CATCH_UP_S behind
            pace_start = self.wall_start + self.lost_time_s
            ahead = (self.world.time_s - sim_start) - (time.monotonic() - pace_start)
            if ahead > 0:
                time.sleep(min(ahead, dt_step * 5))
            dropping = -ahead > MAX_CATCH_UP_S
            if dropping:
                self.lost_time_spells += 0 if was_dropping else 1
                self.lost_time_s += -ahead - MAX_CATCH_UP_S
            was_dropping = dropping
        return self.stats()

    def _px4_power(self) -> None:
        """Cuts PX4's power when a restart is due, starts it again ``down_s`` later, and ends the
        restart when its simulator_mavlink has connected again (a deadline: PX4_CONNECT_TIMEOUT_S)."""
        t = self.world.time_s
        r = self.restart
        if r is None:
            if self.restarts_due and t >= self.restarts_due[0][0]:
                at_s, down_s = self.restarts_due.pop(0)
                was_armed = self.armed
                self.px4.kill()
                self.hil.drop()
                self.motor_cmd = np.zeros(6)  # the ESCs stop without PX4's outputs
                self.armed = False
                self.restart = {"at_s": round(t, 3), "down_s": down_s, "armed_at_cut": was_armed,
                                "started_s": None, "connected_s": None,
                                "_answers_at_cut": self.hil.actuator_messages}
                self.restarts.append(self.restart)
            return
        if r["started_s"] is None:
            if t >= r["at_s"] + r["down_s"]:
                self.px4.start()
                r["started_s"] = round(t, 3)
            return
        if self.hil.try_accept():
            r["connected_s"] = round(t, 3)
            r["_answers_at_connect"] = self.hil.actuator_messages
            self.restart = None
        elif not self.px4.alive():
            self.end_reason = (f"PX4 exited (status {self.px4.returncode()}) while restarting at t={t:.2f} s; "
                               f"last lines of {self.px4.log_path}:\n{self.px4.log_tail()}")
        elif t - r["started_s"] > float(os.environ.get("AEROGRASP_PX4_CONNECT_TIMEOUT_S", PX4_CONNECT_TIMEOUT_S)):
            self.end_reason = (f"PX4 restarted at t={r['started_s']:.2f} s but its simulator_mavlink did not "
                               f"connect to tcp {self.hil.host}:{self.hil.port} again")

    def stats(self) -> dict:
        wall = time.monotonic() - self.wall_start if self.wall_start else 0.0
        sim = self.world.time_s
        ulog = self.px4.ulog()
        return {
            "autopilot": "px4",
            "sim_time_s": round(sim, 3), "wall_time_s": round(wall, 3),
            "realtime_factor": round(sim / wall, 3) if wall > 0 else None,
            "hil_sensor_sent": self.sensors.sensor_messages, "hil_actuator_received": self.hil.actuator_messages,
            "lockstep_stalls": self.stalls, "max_answer_wait_ms": round(self.max_answer_wait_ms, 1),
            "lost_time_s": round(self.lost_time_s, 3), "lost_time_spells": self.lost_time_spells,
            "hil_send_timeouts": self.hil.send_timeouts,
            "vio_sent": self.vio_out.sent, "vio_outliers": self.vio.outliers,
            "max_tilt_deg": round(self.max_tilt_deg, 2), "crashed": self.crashed,
            "px4_alive": self.px4.alive(), "px4_returncode": self.px4.returncode(),
            "ulog": str(ulog) if ulog else None, "end_reason": self.end_reason,
            # what each PX4 power cut did; answers_since: HIL_ACTUATOR_CONTROLS from the rebooted
            # PX4 (lockstep resumed) until the next cut or now
            "px4_restarts": self._restart_records(),
        }

    def _restart_records(self) -> list[dict]:
        out = []
        for i, r in enumerate(self.restarts):
            rec = {k: v for k, v in r.items() if not k.startswith("_")}
            if "_answers_at_connect" in r:
                until = (self.restarts[i + 1].get("_answers_at_cut", self.hil.actuator_messages)
                         if i + 1 < len(self.restarts) else self.hil.actuator_messages)
                rec["answers_since"] = until - r["_answers_at_connect"]
            out.append(rec)
        return out

    def close(self) -> None:
        if self.camera is not None and hasattr(self.camera, "close"):
            self.camera.close()
        if self.arm is not None:
            self.arm.close()
        self.px4.stop()
        self.hil.close()
        self.vio_out.close()
        if self.truth_log:
            self.truth_log.close()
        self.world.close()
        self.lock.release()
