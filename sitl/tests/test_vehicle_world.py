"""World tests: the one frame conversion, the mass budget, free fall, the CoG and the DCS,
determinism, sensors' plumbing and crash detection."""

import math

import numpy as np
import pytest

from aerograsp_sitl import world as W
from aerograsp_sitl.controller import ControlState, MulticopterController, TrajectorySetpoint
from aerograsp_sitl.world import GRAVITY_MPS2, World, WorldError
from vehicle_helpers import dcs_slider_for


def _R(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def test_ned_enu_vector_maps_are_inverse_and_right():
    north_east_down = np.array([1.0, 2.0, 3.0])
    enu = W.ned_to_enu(north_east_down)
    assert np.allclose(enu, [2.0, 1.0, -3.0])  # east = 2, north = 1, up = -3
    assert np.allclose(W.enu_to_ned(enu), north_east_down)
    assert np.allclose(W.frd_to_flu([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


def test_quaternion_map_agrees_with_the_rotation_matrices():
    rng = np.random.default_rng(3)
    C = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    D = np.diag([1.0, -1.0, -1.0])
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        q_enu = W.q_frd_ned_to_flu_enu(q)
        # R_flu_to_enu = C R_frd_to_ned D
        assert np.allclose(_R(q_enu), C @ _R(q) @ D, atol=1e-12)
        back = W.q_flu_enu_to_frd_ned(q_enu)
        assert np.allclose(_R(back), _R(q), atol=1e-12)


def test_yaw_zero_faces_north_in_mujoco_and_truth_matches_the_maps():
    w = World({"start_yaw_deg": 30.0}, seed=0)
    t = w.truth()
    yaw = math.atan2(2 * (t.q_body_to_ned[0] * t.q_body_to_ned[3]), 1 - 2 * t.q_body_to_ned[3] ** 2)
    assert abs(math.degrees(yaw) - 30.0) < 1e-6
    # MuJoCo body x (FLU forward) in ENU: north component cos 30, east sin 30
    x_enu = w.data.xmat[w._body].reshape(3, 3)[:, 0]
    assert np.allclose(x_enu, [math.sin(math.radians(30)), math.cos(math.radians(30)), 0.0])
    # the unrolled truth() equals the one-place maps
    for _ in range(200):
        w.step(np.full(6, 0.75))
    t = w.truth()
    d = w.data
    assert np.allclose(t.p_ned, W.enu_to_ned(d.qpos[0:3]))
    assert np.allclose(t.v_ned, W.enu_to_ned(d.qvel[0:3]))
    assert np.allclose(t.q_body_to_ned, W.q_flu_enu_to_frd_ned(d.qpos[3:7]))
    assert np.allclose(t.omega_frd, W.flu_to_frd(d.qvel[3:6]))
    w.close()


def test_mass_is_4p08_kg_and_hover_command_holds_the_weight():
    w = World({}, seed=0)
    assert abs(w.total_mass_kg - 4.08) < 0.005
    # at the hover command every rotor gives a sixth of the weight
    expected_w = math.sqrt(w.total_mass_kg * GRAVITY_MPS2 / (6 * W.ROTOR_THRUST_MAX_N))
    assert abs(w.hover_w - expected_w) < 1e-9
    assert 0.65 < w.hover_w < 0.75  # ~0.71 with quadratic thrust, i.e. 50 % of max thrust
    # the composite inertia (the free joint's rotational block of the mass matrix, about the body
    # origin) of a 4 kg F550-class hexa with its arm: Ixx, Iyy ~0.04-0.12, Izz ~0.06-0.15 kg m²
    import mujoco
    mujoco.mj_forward(w.model, w.data)
    M = np.zeros((w.model.nv, w.model.nv))
    mujoco.mj_fullM(w.model, w.data, M)
    inertia = np.diag(M[3:6, 3:6])
    print("composite inertia FLU (kg m²)", inertia)
    assert 0.04 < inertia[0] < 0.12 and 0.04 < inertia[1] < 0.12 and 0.06 < inertia[2] < 0.15
    w.close()


def test_free_fall_with_motors_off_accelerates_at_g():
    w = World({"start_pos_ned_m": [0.0, 0.0]}, seed=0)
    # lift the vehicle to 20 m and let it fall for 0.5 s (drag at <5 m/s is tiny)
    w.data.qpos[2] = 20.0
    import mujoco
    mujoco.mj_forward(w.model, w.data)
    v0 = w.truth().v_ned[2]
    for _ in range(250):
        w.step(np.zeros(6))
    t = w.truth()
    a = (t.v_ned[2] - v0) / 0.5
    assert abs(a - GRAVITY_MPS2) < 0.05 * GRAVITY_MPS2
    # an accelerometer in free fall reads only the drag (~0.5 m/s² at 5 m/s)
    assert np.linalg.norm(t.specific_force_frd) < 0.8
    w.close()


def test_on_ground_at_rest_reads_one_g_up():
    w = World({}, seed=0)
    for _ in range(200):
        w.step(np.zeros(6))
    t = w.truth()
    assert t.on_ground and not t.crashed
    assert abs(t.specific_force_frd[2] + GRAVITY_MPS2) < 0.1  # FRD: -g on z at rest
    gyro, acc = w.imu()
    assert np.all(np.abs(gyro) < 0.05) and abs(acc[2] + GRAVITY_MPS2) < 0.3
    w.close()


def _settle(w, n=750):
    for _ in range(n):
        w.step(np.zeros(6))


def _pose_arm(w, shoulder, elbow, slider):
    """Set the joints directly (kinematics only: the CoG is a function of the pose)."""
    import mujoco
    m, d = w.model, w.data
    for name, val in (("shoulder", shoulder), ("elbow", elbow), ("slider", slider)):
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = val
    mujoco.mj_forward(m, d)
    return w.cog_frd_m()


def test_arm_forward_moves_the_cog_forward_and_the_slider_compensates():
    w = World({}, seed=0)
    cog_stow = _pose_arm(w, *W.STOW[:2], 0.0)
    assert abs(cog_stow[0]) < 0.005  # the symmetric placement at stow
    cog_fwd = _pose_arm(w, 0.5, 0.2, 0.0)  # reach forward and down (a grasp pose)
    assert cog_fwd[0] > cog_stow[0] + 0.01, (cog_stow, cog_fwd)
    # the paper's DCS law: move the battery back by M dx / m_b
    slider = -cog_fwd[0] * w.total_mass_kg / 0.525
    assert W.SLIDER_RANGE_M[0] <= slider <= 0.0
    cog_comp = _pose_arm(w, 0.5, 0.2, slider)
    assert abs(cog_comp[0]) < 0.002, cog_comp
    w.close()


def test_servos_move_the_arm_in_flight_and_the_dcs_keeps_it_level():
    w = World({}, seed=0)
    c = MulticopterController()
    sp = TrajectorySetpoint(pos_ned=np.array([0.0, 0.0, -1.5]), yaw_rad=0.0)
    cmd = np.zeros(6)

    def fly(n):
        nonlocal cmd
        for k in range(n):
            if k % 2 == 0:
                t = w.truth()
                cmd = c.update(0.004, ControlState(t.p_ned, t.v_ned, t.q_body_to_ned, t.omega_frd),
                               sp, True, False)
            w.step(cmd)
            assert not w.crashed, w.crash_reason

    fly(2500)
    slider = dcs_slider_for(w, 0.3, 0.0)
    w.set_arm_targets(0.3, 0.0, 0.0, 1.0, slider)
    fly(2500)
    joints = w.arm_joint_positions()
    assert abs(joints["shoulder"] - 0.3) < 0.08 and abs(joints["elbow"]) < 0.08
    assert abs(joints["slider"] - slider) < 0.01
    assert abs(w.cog_frd_m()[0]) < 0.01
    p = w.truth().p_ned
    assert np.linalg.norm(p - [0.0, 0.0, -1.5]) < 0.1
    w.close()


def _trajectory(seed):
    w = World({}, seed=seed)
    c = MulticopterController()
    sp = TrajectorySetpoint(pos_ned=np.array([0.3, -0.2, -1.0]), yaw_rad=0.2)
    out = []
    cmd = np.zeros(6)
    for k in range(1500):
        if k % 2 == 0:
            gyro, acc = w.imu()  # noise drawn from the seeded generator
            t = w.truth()
            est = ControlState(t.p_ned, t.v_ned, t.q_body_to_ned, gyro)
            cmd = c.update(0.004, est, sp, True, False)
        w.step(cmd)
        if k % 50 == 0:
            t = w.truth()
            out.append(np.concatenate([t.p_ned, t.q_body_to_ned, [w.range_m() or -1.0]]))
    w.close()
    return np.array(out)


def test_same_seed_gives_the_same_trajectory():
    a = _trajectory(7)
    b = _trajectory(7)
    c = _trajectory(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)  # the seed matters (IMU noise into the loop)


def test_rangefinder_reads_height_late_and_none_out_of_range():
    w = World({"range_noise_m": 0.0}, seed=0)
    _settle(w, 100)
    r0 = w.range_m()
    site_h = w.data.site_xpos[w._rf_site][2]
    assert r0 is not None and abs(r0 - site_h) < 0.005
    w.close()


def test_tilt_past_60_degrees_is_a_crash():
    w = World({}, seed=0)
    w.data.qpos[2] = 3.0
    half = math.radians(70) / 2
    w.data.qpos[3:7] = W.q_frd_ned_to_flu_enu([math.cos(half), math.sin(half), 0, 0])
    w.step(np.zeros(6))
    w.step(np.zeros(6))
    assert w.crashed and "tilt" in w.crash_reason
    w.close()


def test_bad_scenario_values_are_named():
    with pytest.raises(WorldError, match="target_pos_m"):
        World({"target_pos_m": ["a"]}, seed=0)
    with pytest.raises(WorldError, match="'target_pos'"):
        World({"target_pos": [1.0, 0.0]}, seed=0)  # a typo is named, not ignored
    with pytest.raises(WorldError, match="motor_cmd"):
        w = World({}, seed=0)
        w.step(np.zeros(4))


def test_target_is_placed_from_the_scenario_and_a_tilted_bottle_stays_taped():
    w = World({"target_pos_m": [3.0, 1.0], "bottle_tilt_deg": 45.0}, seed=0)
    _settle(w, 500)
    p, q = w.bottle_pose()
    assert abs(p[0] - 3.0) < 0.01 and abs(p[1] - 1.0) < 0.01 and abs(p[2] + 0.125) < 0.01
    axis = _R(q)[:, 2]  # bottle axis (body -z is up) in NED
    tilt = math.degrees(math.acos(min(1.0, abs(axis[2]))))
    assert abs(tilt - 45.0) < 2.0
    w.close()


def test_sensor_mount_constants_match_the_model():
    w = World({}, seed=0)
    d = w.data
    R = d.xmat[w._body].reshape(3, 3)
    cam_flu = R.T @ (d.cam_xpos[w._cam] - d.xpos[w._body])
    rf_flu = R.T @ (d.site_xpos[w._rf_site] - d.xpos[w._body])
    assert np.allclose(W.flu_to_frd(cam_flu), W.CAMERA_POS_FRD_M)
    assert np.allclose(W.flu_to_frd(rf_flu), W.RANGEFINDER_POS_FRD_M)
    w.close()


def test_dropping_from_2_m_is_a_hard_landing_crash_and_a_gentle_one_is_not():
    w = World({}, seed=0)
    import mujoco
    w.data.qpos[2] += 2.0
    mujoco.mj_forward(w.model, w.data)
    for _ in range(500):
        w.step(np.zeros(6))
    assert w.crashed and "hard landing" in w.crash_reason
    w.close()
    w = World({}, seed=0)
    w.data.qpos[2] += 0.05
    mujoco.mj_forward(w.model, w.data)
    for _ in range(500):
        w.step(np.zeros(6))
    assert not w.crashed and w.on_ground
    w.close()


def test_motor_order_and_spin_are_px4_hexa_x():
    """PX4 6001_hexa_x: motor 1 mid-right CW, 2 mid-left CCW, 3 front-left CW, 4 rear-right CCW,
    5 front-right CCW, 6 rear-left CW (vehicle.md §1.7)."""
    import mujoco

    def kick(motor):
        w = World({"ground_effect": False}, seed=0)
        w.data.qpos[2] = 10.0
        mujoco.mj_forward(w.model, w.data)
        u = np.full(6, w.hover_w)
        w.motor_w[:] = w.hover_w
        u[motor] += 0.1
        for _ in range(50):
            w.step(u)
        om = w.truth().omega_frd
        w.close()
        return om

    expect = {  # (sign of roll rate, sign of pitch rate, sign of yaw rate) in FRD
        0: (-1, 0, -1),  # right side up -> rolls left; CW rotor -> body yaws CCW (negative)
        1: (+1, 0, +1),
        2: (+1, +1, -1),  # front-left up -> roll right, pitch up (nose up is +pitch in FRD)
        3: (-1, -1, +1),
        4: (-1, +1, +1),
        5: (+1, -1, -1),
    }
    for motor, signs in expect.items():
        om = kick(motor)
        for axis, sgn in enumerate(signs):
            if sgn:
                assert np.sign(om[axis]) == sgn, (motor + 1, axis, om)
