"""SET_POSITION_TARGET_LOCAL_NED as PX4's receiver reads it (mavlink_receiver.cpp, px4-wire.md §1.3).

Each *_IGNORE bit turns its field into NaN; position/velocity/acceleration count as controlled when
any of their components is finite. LOCAL_NED and BODY_NED only; in BODY_NED the position is always
NaN, the velocity is rotated by yaw and the acceleration by the full attitude. Every accepted
message is an `offboard_control_mode` heartbeat; the trajectory setpoint itself only matters while
the vehicle is in OFFBOARD.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

IGNORE_X, IGNORE_Y, IGNORE_Z = 1, 2, 4
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 8, 16, 32
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 64, 128, 256
FORCE = 512
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048
FRAME_LOCAL_NED = 1
FRAME_BODY_NED = 8
NAN3 = (math.nan, math.nan, math.nan)


@dataclass
class OffboardSetpoint:
    """PX4's trajectory_setpoint plus the offboard_control_mode flags it implies."""

    pos_ned: np.ndarray
    vel_ned: np.ndarray
    acc_ned: np.ndarray
    yaw_rad: float
    yaw_rate: float

    @property
    def position(self) -> bool:
        return bool(np.isfinite(self.pos_ned).any())

    @property
    def velocity(self) -> bool:
        return bool(np.isfinite(self.vel_ned).any())

    @property
    def acceleration(self) -> bool:
        return bool(np.isfinite(self.acc_ned).any())


def _masked(values, mask: int, bits) -> np.ndarray:
    return np.array([math.nan if mask & b else float(v) for v, b in zip(values, bits)])


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def decode(msg, yaw_rad: float, r_body_to_ned: np.ndarray) -> tuple[OffboardSetpoint | None, str | None]:
    """The setpoint, or None and the STATUSTEXT PX4 sends (None text = dropped silently)."""
    frame = msg.coordinate_frame
    if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
        return None, f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported"
    m = msg.type_mask
    pos = _masked((msg.x, msg.y, msg.z), m, (IGNORE_X, IGNORE_Y, IGNORE_Z))
    vel = _masked((msg.vx, msg.vy, msg.vz), m, (IGNORE_VX, IGNORE_VY, IGNORE_VZ))
    acc = _masked((msg.afx, msg.afy, msg.afz), m, (IGNORE_AX, IGNORE_AY, IGNORE_AZ))
    if np.isfinite(acc).any() and m & FORCE:
        return None, "SET_POSITION_TARGET_LOCAL_NED force not supported"
    if frame == FRAME_BODY_NED:
        pos = np.array(NAN3)
        vel = rot_z(yaw_rad) @ vel
        acc = r_body_to_ned @ acc
    yaw = math.nan if m & IGNORE_YAW else float(msg.yaw)
    yaw_rate = math.nan if m & IGNORE_YAW_RATE else float(msg.yaw_rate)
    sp = OffboardSetpoint(pos, vel, acc, yaw, yaw_rate)
    if not (sp.position or sp.velocity or sp.acceleration):
        return None, "SET_POSITION_TARGET_LOCAL_NED invalid"
    return sp, None
