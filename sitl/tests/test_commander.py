"""Commander and offboard decoding, sans-IO: the rules the wire tests cannot reach cheaply."""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from aerograsp_sitl.px4 import commander as C
from aerograsp_sitl.px4 import offboard
from aerograsp_sitl.px4.params import ParamStore

MAV = mavlink.MAVLink(None, 1, 191)


def est(valid=True):
    return C.EstimateView(np.array([0.0, 0.0, -1.5]), np.zeros(3), 0.0, valid, valid, True)


def sp_msg(frame=1, mask=0x09F8, x=1.0, y=2.0, z=-1.5, vx=0.0, vy=0.0, vz=0.0):
    return MAV.set_position_target_local_ned_encode(0, 1, 1, frame, mask, x, y, z, vx, vy, vz, 0, 0, 0, 0.5, 0)


def test_type_mask_ignore_bits_become_nan():
    sp, err = offboard.decode(sp_msg(), 0.0, np.eye(3))
    assert err is None
    assert sp.position and not sp.velocity and not sp.acceleration
    assert list(sp.pos_ned) == [1.0, 2.0, -1.5] and sp.yaw_rad == 0.5 and math.isnan(sp.yaw_rate)


def test_body_ned_velocity_rotated_by_yaw_and_position_ignored():
    sp, err = offboard.decode(sp_msg(frame=8, mask=0b110_111_000_111, vx=1.0), math.pi / 2, np.eye(3))
    assert err is None and not sp.position
    assert np.allclose(sp.vel_ned, [0.0, 1.0, 0.0], atol=1e-9)


def test_force_bit_with_acceleration_refused():
    sp, err = offboard.decode(sp_msg(mask=0b1_000_111_111), 0.0, np.eye(3))
    assert sp is None and "force" in err.lower()


def test_offboard_loss_actions():
    """Hold for COM_FAIL_ACT_T, then COM_OBL_RC_ACT: 5 = Hold stays in AUTO.LOITER, 3 = RTL, 7 = disarm."""
    for act, expect in ((5, (C.AUTO, C.SUB_LOITER)), (3, (C.AUTO, C.SUB_RTL)), (4, (C.AUTO, C.SUB_LAND))):
        cm = C.Commander(ParamStore({"COM_OBL_RC_ACT": act, "COM_FAIL_ACT_T": 2.0}))
        cm.on_offboard_setpoint(offboard.decode(sp_msg(), 0.0, np.eye(3))[0], 0.0)
        assert cm.arm(0.1, est(), force=False) == C.ACCEPTED
        assert cm.set_mode((C.OFFBOARD, 0), 0.2, est()) == C.ACCEPTED
        cm.landed = False
        for k in range(60):  # 6 s with no setpoints
            cm.update(0.3 + k * 0.1, est(), 0.5)
        assert cm.flown_mode == expect, (act, cm.flown_mode)
    cm = C.Commander(ParamStore({"COM_OBL_RC_ACT": 7, "COM_FAIL_ACT_T": 1.0}))
    cm.on_offboard_setpoint(offboard.decode(sp_msg(), 0.0, np.eye(3))[0], 0.0)
    cm.set_mode((C.OFFBOARD, 0), 0.0, est())
    cm.arm(0.0, est(), force=False)
    cm.landed = False
    for k in range(40):
        cm.update(0.1 + k * 0.1, est(), 0.5)
    assert not cm.armed


def test_hold_without_position_descends():
    cm = C.Commander(ParamStore({"COM_FAIL_ACT_T": 5.0}))
    cm.on_offboard_setpoint(offboard.decode(sp_msg(), 0.0, np.eye(3))[0], 0.0)
    cm.set_mode((C.OFFBOARD, 0), 0.0, est())
    cm.arm(0.0, est(), force=False)
    cm.landed = False
    cm.update(1.5, est(valid=True), 0.5)
    assert cm.failsafe == "hold" and cm.flown_mode == (C.AUTO, C.SUB_LOITER)
    cm.update(1.6, est(valid=False), 0.5)
    assert cm.flown_mode == C.DESCEND and cm.custom_mode() == (C.AUTO, C.SUB_LAND)
    sp = cm.setpoint(est(valid=False))
    assert np.isnan(sp.pos_ned).all() and sp.vel_ned[2] > 0


def test_disarm_in_air_needs_force():
    cm = C.Commander(ParamStore())
    cm.arm(0.0, est(), force=True)
    cm.landed = False
    assert cm.disarm(1.0, force=False) == C.TEMPORARILY_REJECTED and cm.armed
    assert cm.disarm(1.0, force=True) == C.ACCEPTED and not cm.armed
