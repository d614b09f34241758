"""End-to-end physics of a grasp on truth: the arm reaches out (the DCS slider compensating),
the vehicle flies the open gripper around the bottle, the fingers close and hold it by friction
while the vehicle climbs. Guards the model details a mission depends on (reach, friction,
servo strength, CoG compensation) without any daemon."""

import math

import numpy as np

from aerograsp_sitl.controller import ControlState, MulticopterController, TrajectorySetpoint
from aerograsp_sitl.world import ARM_BASE_FRD_M, ARM_L1_M, ARM_L2_M, World
from vehicle_helpers import dcs_slider_for


def _flyer(w):
    ctrl = MulticopterController()
    cmd = np.zeros(6)

    def fly(x, z, seconds, y=0.0):
        nonlocal cmd
        sp = TrajectorySetpoint(pos_ned=np.array([x, y, z]), yaw_rad=0.0)
        for k in range(int(seconds / w.dt_s)):
            if k % 2 == 0:
                t = w.truth()
                cmd = ctrl.update(0.004, ControlState(t.p_ned, t.v_ned, t.q_body_to_ned,
                                                      t.omega_frd), sp, True, False)
            w.step(cmd)
            assert not w.crashed, w.crash_reason

    return fly


def test_gripper_holds_the_bottle_by_friction_while_climbing():
    w = World({"target_pos_m": [2.0, 0.0]}, seed=0)
    fly = _flyer(w)
    shoulder = 0.6
    reach_x = ARM_BASE_FRD_M[0] + (ARM_L1_M + ARM_L2_M) * math.cos(shoulder)
    reach_z = ARM_BASE_FRD_M[2] + (ARM_L1_M + ARM_L2_M) * math.sin(shoulder)
    fly(0.8, -1.2, 4.0)
    slider = dcs_slider_for(w, shoulder, 0.0)
    w.set_arm_targets(shoulder, 0.0, 0.0, 1.0, slider)
    fly(0.8, -1.2, 3.0)
    assert abs(w.cog_frd_m()[0]) < 0.005  # the DCS keeps the CoG centred
    z_grasp = -(0.18 + reach_z)  # grasp point at the bottle's label, 18 cm above the ground
    fly(2.0 - reach_x - 0.25, z_grasp, 4.0)
    fly(2.0 - reach_x, z_grasp, 4.0)
    grasp = w.data.site_xpos[w.model.site("grasp").id]
    p_bottle, _ = w.bottle_pose()
    assert abs(grasp[1] - p_bottle[0]) < 0.03 and abs(grasp[0] - p_bottle[1]) < 0.01  # ENU vs NED
    w.set_arm_targets(shoulder, 0.0, 0.0, 0.0, slider)
    fly(2.0 - reach_x, z_grasp, 1.5)
    half_gap = w.arm_joint_positions()["finger_l"]
    assert 0.02 < half_gap < 0.0325  # stopped by the bottle (d 6.5 cm), squeezing it
    fly(2.0 - reach_x, z_grasp - 0.6, 4.0)
    p_bottle, _ = w.bottle_pose()
    assert p_bottle[2] < -0.5, p_bottle  # lifted 0.5 m off the cube with the vehicle
    p_cube, _ = w.cube_pose()
    assert abs(p_cube[2] + 0.05) < 0.01  # the cube stayed
    w.close()


def test_tilted_bottle_is_grasped_with_the_wrist_turned_and_the_tape_peels():
    """The paper's oblique test: the bottle taped at 30° (about the line of sight); the wrist
    turned by the same angle closes across it; the tape holds through the close (finger contact
    never peels it) and peels under the lift's pull, and the bottle comes up in the fingers."""
    w = World({"target_pos_m": [2.0, 0.0], "bottle_tilt_deg": 30.0}, seed=0)
    fly = _flyer(w)
    shoulder, wrist = 0.6, math.radians(30.0)
    reach_x = ARM_BASE_FRD_M[0] + (ARM_L1_M + ARM_L2_M) * math.cos(shoulder)
    reach_z = ARM_BASE_FRD_M[2] + (ARM_L1_M + ARM_L2_M) * math.sin(shoulder)
    fly(0.8, -1.2, 4.0)
    slider = dcs_slider_for(w, shoulder, 0.0)
    w.set_arm_targets(shoulder, 0.0, wrist, 1.0, slider)
    fly(0.8, -1.2, 3.0)
    assert w.tape_active
    p, q = w.bottle_pose()
    qw, qx, qy, qz = q
    down_axis = np.array([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)])
    centre = p - 0.08 * down_axis
    z_grasp = centre[2] - reach_z
    fly(centre[0] - reach_x - 0.25, z_grasp, 4.0, y=centre[1])
    fly(centre[0] - reach_x, z_grasp, 4.0, y=centre[1])
    w.set_arm_targets(shoulder, 0.0, wrist, 0.0, slider)
    fly(centre[0] - reach_x, z_grasp, 1.5, y=centre[1])
    assert w.tape_active
    fly(centre[0] - reach_x, z_grasp - 0.6, 4.0, y=centre[1])
    assert not w.tape_active
    p, _ = w.bottle_pose()
    assert p[2] < -0.5, p
    assert w.bottle_held()
    w.close()
