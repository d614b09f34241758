"""The VIO stand-in's wire: its samples as MAVLink ODOMETRY (estimator_type VIO) on UDP to the
daemon's VIO port, the way a VINS-mono bridge on the companion would send them: pose in the VIO's
own world frame, declared MAV_FRAME_LOCAL_FLU (gravity-aligned, z up, heading arbitrary: where
VINS-mono was initialised, not north), velocity in that same world frame (child_frame_id
LOCAL_FLU), ENU/ROS axis conventions.

Shared by both simulators (stand-in and real PX4): what goes to the daemon must not depend on
which autopilot flies. The scenario's ``faults.vio_dropouts`` silence it here.
"""

from __future__ import annotations

import math
import socket

from pymavlink.dialects.v20 import common as mavlink

VIO_COMPID = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY


class VioOut:
    def __init__(self, remote: tuple[str, int], noise_m: float, blocked=lambda t_s: False, sysid: int = 1):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.remote = remote
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=VIO_COMPID)
        self.var_m2 = noise_m ** 2
        self.blocked = blocked
        self.sent = 0

    def send(self, samples) -> None:
        for s in samples:
            if self.blocked(s.stamp_s):
                continue
            nan21 = [math.nan] * 21
            pose_cov = [0.0] * 21
            pose_cov[0] = pose_cov[6] = pose_cov[11] = self.var_m2
            pose_cov[15] = pose_cov[18] = pose_cov[20] = 0.003 ** 2
            msg = self.mav.odometry_encode(
                int(s.stamp_s * 1e6), mavlink.MAV_FRAME_LOCAL_FLU, mavlink.MAV_FRAME_LOCAL_FLU,
                float(s.p_enu[0]), float(s.p_enu[1]), float(s.p_enu[2]), [float(x) for x in s.q_flu_to_enu],
                float(s.v_enu[0]), float(s.v_enu[1]), float(s.v_enu[2]), math.nan, math.nan, math.nan,
                pose_cov, nan21, s.reset_counter & 0xFF, mavlink.MAV_ESTIMATOR_TYPE_VIO, 100)
            try:
                self.sock.sendto(msg.pack(self.mav), self.remote)
                self.sent += 1
            except OSError:
                pass

    def close(self) -> None:
        self.sock.close()
