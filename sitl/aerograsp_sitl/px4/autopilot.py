"""The PX4 stand-in's core: MAVLink messages and sensor samples in, MAVLink messages out.

Sans-IO: the caller passes the time (seconds since boot) with everything and sends what `poll`
returns. `handle` routes a received message the way PX4's mavlink receiver does (target checks,
commands from PX4's own sysid/compid dropped, no ACK on a wrong target); `on_imu` / `on_range` /
`on_baro` feed the estimator; `control` gives the controller its trajectory setpoint.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import commander as cmdr
from . import offboard, params as params_mod
from .ekf import Ekf, EvSample
from .streams import StreamScheduler
from .timesync import Timesync

INT32_MAX = 2**31 - 1
HOME_LAT_E7, HOME_LON_E7, HOME_ALT_MM = 473977420, 85455940, 488000  # PX4 SITL's default home
CAPABILITIES = (1 | 2 | 4 | 8 | 32 | 128 | 256 | 1024 | 8192 | 16384 | 32768)
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0 release
EV_ESTIMATOR_TYPES = (0, 1, 2, 3)
MOCAP_ESTIMATOR_TYPE = 6


def quat_to_rot(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_to_euler(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def euler_to_quat(roll, pitch, yaw) -> np.ndarray:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def _text(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


class Autopilot:
    def __init__(self, param_overrides: dict | None = None, sysid: int = 1, compid: int = 1):
        self.sysid, self.compid = sysid, compid
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.params = params_mod.ParamStore(param_overrides)
        self.reboot_requested = False
        self._boot()

    def _boot(self) -> None:
        self.ekf = Ekf(self.params)
        self.commander = cmdr.Commander(self.params)
        self.timesync = Timesync()
        self.streams = StreamScheduler()
        self.out: list = []
        self.q = np.array([1.0, 0.0, 0.0, 0.0])
        self.omega_frd = np.zeros(3)
        self.range_m: float | None = None
        self.range_seen = False
        self.baro_alt_m = 0.0
        self.thrust_mean = 0.0
        self.battery_mah_used = 0.0
        self.last_t_s = 0.0
        self.attitude_valid = False
        self.home_set = False
        self.home_ned = np.zeros(3)
        self.ev_received = 0
        self.ev_fused = 0

    def reboot(self) -> None:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: reboot-required parameters take effect."""
        self.params.reboot()
        self._boot()
        self.reboot_requested = True

    # ---- estimator inputs -------------------------------------------------------------------
    def on_imu(self, t_s: float, accel_frd, gyro_frd, q_body_to_ned) -> None:
        self.q = np.asarray(q_body_to_ned, float)
        self.omega_frd = np.asarray(gyro_frd, float)
        r = quat_to_rot(self.q)
        self.ekf.predict(t_s, accel_frd, r)
        self.ekf.step_time(t_s)
        self.attitude_valid = True

    def on_range(self, t_s: float, range_m: float | None) -> None:
        self.range_m = range_m
        self.range_seen = True
        self.ekf.fuse_range(t_s, range_m, quat_to_rot(self.q))

    def on_baro(self, t_s: float, alt_m: float) -> None:
        self.baro_alt_m = alt_m
        self.ekf.fuse_baro(t_s, alt_m)

    def estimate(self, t_s: float) -> cmdr.EstimateView:
        _, _, yaw = quat_to_euler(self.q)
        return cmdr.EstimateView(self.ekf.p.copy(), self.ekf.v.copy(), yaw, self.ekf.xy_valid(t_s),
                                 self.ekf.z_valid(t_s), self.attitude_valid)

    def control(self, t_s: float, thrust_mean: float):
        """Run commander for this instant; (setpoint or None, armed, landed)."""
        self.thrust_mean = thrust_mean
        dt = max(t_s - self.last_t_s, 0.0)
        self.last_t_s = t_s
        if self.commander.armed:
            self.battery_mah_used += (2.0 + 40.0 * thrust_mean) * dt / 3.6
        est = self.estimate(t_s)
        self.commander.update(t_s, est, thrust_mean)
        if not self.home_set and est.xy_valid:
            self.home_set, self.home_ned = True, est.p_ned.copy()
        if self.commander.home_ned is not None:
            self.home_set, self.home_ned = True, self.commander.home_ned
        return self.commander.setpoint(est), self.commander.armed, self.commander.landed

    # ---- MAVLink in -------------------------------------------------------------------------
    def _targets_us(self, target_system: int, target_component: int) -> bool:
        return target_system in (self.sysid, 0) and target_component in (self.compid, 0)

    def handle(self, msg, t_s: float) -> None:
        t = msg.get_type()
        now_us = int(t_s * 1e6)
        if t == "TIMESYNC":
            reply = self.timesync.handle(msg, self.mav, now_us)
            if reply is not None:
                self.out.append(reply)
            for w in self.timesync.warnings:
                self.statustext(4, w)
            self.timesync.warnings.clear()
        elif t in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, t_s)
        elif t == "SET_MODE":
            if msg.target_system != self.sysid:
                return
            cm = msg.custom_mode
            result = self.commander.do_set_mode(msg.base_mode, (cm >> 16) & 0xFF, (cm >> 24) & 0xFF,
                                                t_s, self.estimate(t_s))
            self._ack(msg, mavlink.MAV_CMD_DO_SET_MODE, result)
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            if not self._targets_us(msg.target_system, msg.target_component):
                return
            if int(self.params.get("MAV_FWDEXTSP")) == 0:
                return
            _, _, yaw = quat_to_euler(self.q)
            sp, err = offboard.decode(msg, yaw, quat_to_rot(self.q))
            if err:
                self.statustext(3, err)
                return
            self.commander.on_offboard_setpoint(sp, t_s)
        elif t in ("PARAM_SET", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST"):
            self.out.extend(self.params.handle(msg, self.mav, self.sysid, self.compid))
        elif t == "ODOMETRY":
            self._odometry(msg, t_s)
        elif t == "VISION_POSITION_ESTIMATE":
            self._vision_position(msg, t_s)

    def _odometry(self, msg, t_s: float) -> None:
        et = msg.estimator_type
        if et == MOCAP_ESTIMATOR_TYPE:
            return  # goes to vehicle_mocap_odometry, which EKF2 does not read
        if et not in EV_ESTIMATOR_TYPES:
            self.statustext(3, f"ODOMETRY: estimator_type {et} unsupported")
            return
        x, y, z = msg.x, msg.y, msg.z
        f = msg.frame_id
        if f in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
            p = np.array([x, y, z], float)
        elif f == mavlink.MAV_FRAME_LOCAL_ENU:
            p = np.array([y, x, -z], float)
        elif f == mavlink.MAV_FRAME_LOCAL_FLU:
            p = np.array([x, -y, -z], float)
        else:
            p = np.full(3, math.nan)
        vx, vy, vz = msg.vx, msg.vy, msg.vz
        c = msg.child_frame_id
        if c in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
            v = np.array([vx, vy, vz], float)
        elif c == mavlink.MAV_FRAME_LOCAL_ENU:
            v = np.array([vy, vx, -vz], float)
        elif c == mavlink.MAV_FRAME_LOCAL_FLU:
            v = np.array([vx, -vy, -vz], float)
        elif c in (mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
            v = quat_to_rot(self.q) @ np.array([vx, vy, vz], float)
        else:
            v = None
        if v is not None and not np.isfinite(v).any():
            v = None
        naive = et == 1
        pc, vc = list(msg.pose_covariance), list(msg.velocity_covariance)
        pos_var = None if naive else np.array([pc[0], pc[6], pc[11]], float)
        vel_var = None if naive else np.array([vc[0], vc[6], vc[11]], float)
        if f in (mavlink.MAV_FRAME_LOCAL_ENU,) and pos_var is not None:
            pos_var = pos_var[[1, 0, 2]]
        stamp_us = self.timesync.sync_stamp(msg.time_usec, int(t_s * 1e6))
        sample = EvSample(stamp_us / 1e6, p, v, pos_var, vel_var, msg.reset_counter, msg.quality)
        self.ev_received += 1
        if self.ekf.fuse_ev(sample, t_s):
            self.ev_fused += 1

    def _vision_position(self, msg, t_s: float) -> None:
        p = np.array([msg.x, msg.y, msg.z], float)
        cov = list(msg.covariance)
        pos_var = np.array([cov[0], cov[6], cov[11]], float)
        stamp_us = self.timesync.sync_stamp(msg.usec, int(t_s * 1e6))
        sample = EvSample(stamp_us / 1e6, p, None, pos_var, None, msg.reset_counter, 0)
        self.ev_received += 1
        if self.ekf.fuse_ev(sample, t_s):
            self.ev_fused += 1

    def _ack(self, msg, command: int, result: int) -> None:
        self.out.append(self.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                    msg.get_srcComponent()))

    def _command(self, msg, t_s: float) -> None:
        if not self._targets_us(msg.target_system, msg.target_component):
            return  # current PX4: ignored, no ACK
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            return  # "ignoring CMD with same SYS/COMP"
        is_long = msg.get_type() == "COMMAND_LONG"
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        p5, p6 = (msg.param5, msg.param6) if is_long else (msg.x, msg.y)
        p7 = msg.param7 if is_long else msg.z
        c = msg.command
        if is_long and abs(p5 - INT32_MAX) < 1 and abs(p6 - INT32_MAX) < 1:
            return self._ack(msg, c, cmdr.DENIED)
        est = self.estimate(t_s)
        result = cmdr.UNSUPPORTED
        if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if p[2] != 0 or p[3] != 0 or p7 != 0:
                result = cmdr.FAILED
            else:
                result = cmdr.ACCEPTED if self.streams.set_interval(p[0], p[1], t_s) else cmdr.FAILED
        elif c == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            self.out.append(self.mav.message_interval_encode(int(p[0]), self.streams.interval_us(p[0])))
            result = cmdr.ACCEPTED
        elif c == mavlink.MAV_CMD_REQUEST_MESSAGE:
            m = self.build(int(p[0]), t_s)
            if m is not None:
                self.out.append(m)
            result = cmdr.ACCEPTED if m is not None else cmdr.DENIED
        elif c == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.out.append(self.build(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, t_s))
            result = cmdr.ACCEPTED
        elif c == mavlink.MAV_CMD_GET_HOME_POSITION:
            m = self.build(mavlink.MAVLINK_MSG_ID_HOME_POSITION, t_s)
            if m is not None:
                self.out.append(m)
            result = cmdr.ACCEPTED if m is not None else cmdr.DENIED
        elif c == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = round(p[1]) == cmdr.ARM_FORCE_CODE
            if round(p[0]) == 1:
                result = self.commander.arm(t_s, est, force)
            elif round(p[0]) == 0:
                result = self.commander.disarm(t_s, force)
            else:
                self.statustext(3, "Unsupported ARM_DISARM param")
                result = cmdr.DENIED
        elif c == mavlink.MAV_CMD_DO_SET_MODE:
            result = self.commander.do_set_mode(p[0], p[1], p[2], t_s, est)
        elif c == mavlink.MAV_CMD_NAV_TAKEOFF:
            self.commander.takeoff_alt_m = None
            result = self.commander.set_mode((cmdr.AUTO, cmdr.SUB_TAKEOFF), t_s, est)
        elif c == mavlink.MAV_CMD_NAV_LAND:
            result = self.commander.set_mode((cmdr.AUTO, cmdr.SUB_LAND), t_s, est)
        elif c == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = self.commander.set_mode((cmdr.AUTO, cmdr.SUB_RTL), t_s, est)
        elif c == mavlink.MAV_CMD_MISSION_START:
            result = self.commander.set_mode((cmdr.AUTO, cmdr.SUB_MISSION), t_s, est)
        elif c == mavlink.MAV_CMD_DO_SET_HOME:
            if round(p[0]) == 1 and est.xy_valid:
                self.commander.home_ned = est.p_ned.copy()
                result = cmdr.ACCEPTED
            else:
                result = cmdr.DENIED
        elif c == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            if round(p[0]) != 1:
                result = cmdr.UNSUPPORTED
            elif self.commander.armed:
                result = cmdr.DENIED
            else:
                self._ack(msg, c, cmdr.ACCEPTED)
                pending = self.out  # the ACK leaves before the reboot
                self.reboot()
                self.out = pending
                return
        self._ack(msg, c, result)

    # ---- MAVLink out ------------------------------------------------------------------------
    def statustext(self, severity: int, text: str) -> None:
        """PX4 splits texts longer than 50 bytes into chunks sharing a non-zero id."""
        raw = text.encode("ascii", "replace")
        if len(raw) <= 50:
            self.out.append(self.mav.statustext_encode(severity, raw))
            return
        self._text_id = getattr(self, "_text_id", 0) % 65535 + 1
        chunks = [raw[i:i + 50] for i in range(0, len(raw), 50)]
        for seq, chunk in enumerate(chunks):
            self.out.append(self.mav.statustext_encode(severity, chunk, self._text_id, seq))

    def poll(self, t_s: float) -> list:
        """Everything to send now: replies, texts, a list burst, and the due streams."""
        for sev, text in self.commander.texts:
            self.statustext(sev, text)
        self.commander.texts.clear()
        out = self.out
        self.out = []
        out.extend(self.params.poll_list(self.mav))
        for name in self.streams.due(t_s):
            m = self.build(getattr(mavlink, "MAVLINK_MSG_ID_" + name), t_s)
            if m is not None:
                out.append(m)
        return out

    def heartbeat(self):
        c = self.commander
        main, sub = c.custom_mode()
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if c.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if main == cmdr.AUTO:
            base |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                     | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
        elif main in (cmdr.POSCTL, cmdr.ALTCTL, cmdr.STABILIZED, cmdr.MANUAL):
            base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if main != cmdr.MANUAL:
                base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        elif main == cmdr.OFFBOARD:
            base |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if not self.attitude_valid:
            status = mavlink.MAV_STATE_UNINIT
        elif not c.armed:
            status = mavlink.MAV_STATE_STANDBY
        elif c.failsafe is not None:
            status = mavlink.MAV_STATE_CRITICAL
        else:
            status = mavlink.MAV_STATE_ACTIVE
        mav_type = int(self.params.get("MAV_TYPE"))
        return self.mav.heartbeat_encode(mav_type, mavlink.MAV_AUTOPILOT_PX4, base,
                                         (main << 16) | (sub << 24), status)

    def build(self, msg_id: int, t_s: float):
        """One message of a stream (None when PX4 would have nothing to send)."""
        ms = int(t_s * 1000) & 0xFFFFFFFF
        us = int(t_s * 1e6)
        ekf = self.ekf
        M = mavlink
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if msg_id == M.MAVLINK_MSG_ID_TIMESYNC:
            return self.timesync.request(self.mav, us)
        roll, pitch, yaw = quat_to_euler(self.q)
        w = self.omega_frd
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            return self.mav.attitude_encode(ms, roll, pitch, yaw, w[0], w[1], w[2]) if self.attitude_valid else None
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            if not self.attitude_valid:
                return None
            q = self.q
            return self.mav.attitude_quaternion_encode(ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2])
        valid = ekf.xy_valid(t_s)
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if not valid:
                return None
            p, v = ekf.p, ekf.v
            return self.mav.local_position_ned_encode(ms, p[0], p[1], p[2], v[0], v[1], v[2])
        if msg_id == M.MAVLINK_MSG_ID_ODOMETRY:
            if not self.attitude_valid:
                return None
            p = ekf.p
            v_body = quat_to_rot(self.q).T @ ekf.v
            ps, vs = ekf.pos_std_m() ** 2, ekf.vel_std_mps() ** 2
            pose_cov = [math.nan] * 21
            vel_cov = [math.nan] * 21
            pose_cov[0], pose_cov[6], pose_cov[11] = ps
            vel_cov[0], vel_cov[6], vel_cov[11] = vs
            if not valid:
                p = np.full(3, math.nan)
            return self.mav.odometry_encode(us, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, p[0], p[1], p[2],
                                            list(self.q), v_body[0], v_body[1], v_body[2], w[0], w[1], w[2],
                                            pose_cov, vel_cov, ekf.pos_resets & 0xFF,
                                            M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100 if valid else 0)
        if msg_id == M.MAVLINK_MSG_ID_ALTITUDE:
            db = ekf.dist_bottom_m()
            return self.mav.altitude_encode(us, self.baro_alt_m, self.baro_alt_m + HOME_ALT_MM / 1000,
                                            -ekf.p[2], self.home_ned[2] - ekf.p[2], math.nan,
                                            db if db is not None else math.nan)
        if msg_id == M.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            if not self.range_seen:
                return None
            r = self.range_m
            cur = int(round(r * 100)) if r is not None else 1201
            return self.mav.distance_sensor_encode(ms, 10, 1200, max(0, min(cur, 65535)),
                                                   M.MAV_DISTANCE_SENSOR_LASER, 0, M.MAV_SENSOR_ROTATION_PITCH_270,
                                                   0, 0.0, 0.0, [0, 0, 0, 0], 100 if r is not None else 0)
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return self.mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self.commander.landed_state())
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_LASER_POSITION
                       | M.MAV_SYS_STATUS_SENSOR_VISION_POSITION | M.MAV_SYS_STATUS_AHRS
                       | M.MAV_SYS_STATUS_SENSOR_BATTERY)
            health = sensors if valid else sensors & ~M.MAV_SYS_STATUS_SENSOR_VISION_POSITION
            volts, remaining = self._battery()
            return self.mav.sys_status_encode(sensors, sensors, health, 150, int(volts * 1000),
                                              int((2.0 + 40.0 * self.thrust_mean) * 100), remaining,
                                              0, 0, 0, 0, 0, 0)
        if msg_id == M.MAVLINK_MSG_ID_ESTIMATOR_STATUS:
            flags = 0
            if self.attitude_valid:
                flags |= M.ESTIMATOR_ATTITUDE
            if valid:
                flags |= M.ESTIMATOR_VELOCITY_HORIZ | M.ESTIMATOR_POS_HORIZ_REL
            if ekf.z_valid(t_s):
                flags |= M.ESTIMATOR_VELOCITY_VERT | M.ESTIMATOR_POS_VERT_ABS
            if ekf.dist_bottom_m() is not None:
                flags |= M.ESTIMATOR_POS_VERT_AGL
            if not ekf.horizontal_aided(t_s):
                flags |= M.ESTIMATOR_CONST_POS_MODE
            ps = ekf.pos_std_m()
            return self.mav.estimator_status_encode(us, flags, 0.0, math.sqrt(ekf.pos_test_ratio),
                                                    math.sqrt(ekf.hgt_test_ratio), 0.0, 0.0, 0.0,
                                                    float(np.hypot(ps[0], ps[1])), float(ps[2]))
        if msg_id == M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            sp = self.commander.setpoint(self.estimate(t_s))
            if sp is None:
                return None
            mask = 0
            vals = []
            for arr, bits in ((sp.pos_ned, (1, 2, 4)), (sp.vel_ned, (8, 16, 32)), (sp.acc_ned, (64, 128, 256))):
                for val, bit in zip(arr, bits):
                    if not math.isfinite(val):
                        mask |= bit
                    vals.append(float(val) if math.isfinite(val) else 0.0)
            if not math.isfinite(sp.yaw_rad):
                mask |= 1024
            if not math.isfinite(sp.yaw_rate):
                mask |= 2048
            return self.mav.position_target_local_ned_encode(ms, M.MAV_FRAME_LOCAL_NED, mask, *vals,
                                                             sp.yaw_rad if math.isfinite(sp.yaw_rad) else 0.0,
                                                             sp.yaw_rate if math.isfinite(sp.yaw_rate) else 0.0)
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            if not self.home_set:
                return None
            h = self.home_ned
            return self.mav.home_position_encode(HOME_LAT_E7, HOME_LON_E7, HOME_ALT_MM, h[0], h[1], h[2],
                                                 [1, 0, 0, 0], 0, 0, 0, us)
        if msg_id == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            volts, remaining = self._battery()
            cells = int(self.params.get("BAT1_N_CELLS"))
            cell_mv = int(volts * 1000 / max(cells, 1))
            voltages = [cell_mv] * cells + [65535] * (10 - cells)
            return self.mav.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500,
                                                  voltages[:10], int((2.0 + 40.0 * self.thrust_mean) * 100),
                                                  int(self.battery_mah_used), -1, remaining)
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.mav.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0,
                                                     [0] * 8, [0] * 8, [0] * 8, 0, 0, 1)
        return None

    def _battery(self) -> tuple[float, int]:
        capacity = 5000.0
        frac = max(0.0, 1.0 - self.battery_mah_used / capacity)
        cells = int(self.params.get("BAT1_N_CELLS"))
        volts = cells * (3.5 + 0.7 * frac) - 0.002 * (40.0 * self.thrust_mean)
        return volts, int(round(frac * 100))
