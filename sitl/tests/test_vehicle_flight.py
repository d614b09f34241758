"""Vehicle flight tests: the PX4-like cascade flies the MuJoCo hexacopter on truth feedback.

Hover and step figures are asserted against the brief's limits (σ < 2 cm per axis, < 20 %
overshoot); the simulation runs as fast as it can (no wall clock is involved)."""

import math

import numpy as np
import pytest

from aerograsp_sitl.controller import ControlState, MulticopterController, TrajectorySetpoint
from aerograsp_sitl.world import GRAVITY_MPS2, World

CTRL_DIV = 2  # controller at 250 Hz on the 500 Hz physics


def fly(world, ctrl, sp, duration_s, armed=True, landed=False, noisy_gyro=False):
    """Run the closed loop on truth for duration_s; returns (t, p_ned) samples at 250 Hz.
    With noisy_gyro the rate loop flies on the simulated IMU's gyro instead of the true rates."""
    n = int(round(duration_s / world.dt_s))
    cmd = np.zeros(6)
    out = []
    for k in range(n):
        if k % CTRL_DIV == 0:
            t = world.truth()
            omega = world.imu()[0] if noisy_gyro else t.omega_frd
            est = ControlState(t.p_ned, t.v_ned, t.q_body_to_ned, omega)
            cmd = ctrl.update(CTRL_DIV * world.dt_s, est, sp, armed, landed)
            out.append((world.time_s, *t.p_ned))
        world.step(cmd)
        assert not world.crashed, world.crash_reason
    return np.array(out)


@pytest.fixture
def world():
    w = World({"downwash": True}, seed=1)
    yield w
    w.close()


def test_takeoff_and_hover_holds_1p5_m_within_2_cm(world):
    ctrl = MulticopterController()
    sp = TrajectorySetpoint(pos_ned=np.array([0.0, 0.0, -1.5]), yaw_rad=0.0)
    fly(world, ctrl, sp, 6.0, noisy_gyro=True)
    hold = fly(world, ctrl, sp, 10.0, noisy_gyro=True)
    p = hold[:, 1:]
    sigma = p.std(axis=0)
    cm = sigma * 100
    print(f"hover sigma (truth, IMU gyro) x/y/z = {cm[0]:.3f} / {cm[1]:.3f} / {cm[2]:.3f} cm")
    assert np.all(sigma < 0.02), sigma
    assert abs(p[:, 2].mean() + 1.5) < 0.03
    assert np.all(np.abs(p[:, :2].mean(axis=0)) < 0.03)
    assert not world.truth().on_ground


def test_one_metre_step_in_x_overshoots_less_than_20_percent(world):
    ctrl = MulticopterController()
    fly(world, ctrl, TrajectorySetpoint(pos_ned=np.array([0.0, 0.0, -1.5]), yaw_rad=0.0), 6.0)
    step = fly(world, ctrl, TrajectorySetpoint(pos_ned=np.array([1.0, 0.0, -1.5]), yaw_rad=0.0), 8.0)
    x = step[:, 1]
    overshoot = x.max() - 1.0
    print(f"step overshoot {overshoot*100:.1f} %")
    assert overshoot < 0.20
    assert abs(x[-1] - 1.0) < 0.05
    assert np.all(np.abs(step[:, 3] + 1.5) < 0.1)  # altitude held while moving


def test_velocity_setpoint_with_nan_position_flies_velocity_control(world):
    ctrl = MulticopterController()
    fly(world, ctrl, TrajectorySetpoint(pos_ned=np.array([0.0, 0.0, -1.5]), yaw_rad=0.0), 5.0)
    sp = TrajectorySetpoint(pos_ned=np.array([math.nan, math.nan, -1.5]),
                            vel_ned=np.array([0.0, 0.5, math.nan]), yaw_rad=0.0)
    fly(world, ctrl, sp, 5.0)
    t = world.truth()
    assert abs(t.v_ned[1] - 0.5) < 0.05
    assert abs(t.p_ned[2] + 1.5) < 0.1


def test_yaw_setpoint_is_reached(world):
    ctrl = MulticopterController()
    fly(world, ctrl, TrajectorySetpoint(pos_ned=np.array([0.0, 0.0, -1.5]), yaw_rad=0.0), 4.0)
    fly(world, ctrl, TrajectorySetpoint(pos_ned=np.array([0.0, 0.0, -1.5]), yaw_rad=1.0), 6.0)
    q = world.truth().q_body_to_ned
    yaw = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
    assert abs(yaw - 1.0) < 0.03


def test_disarmed_gives_zero_motors_and_landed_freezes_integrators():
    ctrl = MulticopterController()
    est = ControlState(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3))
    sp = TrajectorySetpoint(pos_ned=np.array([0.0, 0.0, -1.5]))
    assert np.all(ctrl.update(0.004, est, sp, armed=False, landed=True) == 0.0)
    for _ in range(100):
        cmd = ctrl.update(0.004, est, sp, armed=True, landed=True)
    assert ctrl.vel_int == [0.0, 0.0, 0.0] and ctrl.rate_int == [0.0, 0.0, 0.0]
    assert np.all(cmd > 0.0)  # it still asks to climb
    for _ in range(10):
        ctrl.update(0.004, est, sp, armed=True, landed=False)
    assert ctrl.vel_int[2] != 0.0


def test_hover_thrust_matches_the_airframe():
    w = World({}, seed=0)
    ctrl = MulticopterController()
    # the normalised hover thrust PX4 needs: weight over six rotors' maximum thrust
    expected = w.total_mass_kg * GRAVITY_MPS2 / (6 * w.thrust_max_n)
    assert abs(ctrl.hover_thrust - expected) < 0.01
    w.close()


def test_saturated_allocation_reduces_thrust_not_attitude():
    ctrl = MulticopterController()
    act = ctrl._allocate((0.5, 0.0, 0.0), 0.95)  # full roll demand at near-full thrust
    assert max(act) <= 1.0 and min(act) >= 0.0
    # roll authority kept: right (motor 1) low, left (motor 2) high, thrust reduced
    assert act[1] - act[0] > 0.9
    assert sum(act) / 6 < 0.95


def test_landed_without_takeoff_request_stays_on_the_ground_at_min_thrust(world):
    ctrl = MulticopterController()
    here = world.truth().p_ned
    sp = TrajectorySetpoint(pos_ned=here.copy(), yaw_rad=0.0)  # hold where it stands
    fly(world, ctrl, sp, 2.0, landed=True)
    t = world.truth()
    assert t.on_ground and abs(t.p_ned[2] - here[2]) < 0.005
    assert np.allclose(ctrl.actuator_sp, ctrl.params["MPC_THR_MIN"], atol=0.02)
    # a setpoint 1 m up is a take-off request: it climbs although still "landed"
    fly(world, ctrl, TrajectorySetpoint(pos_ned=here + [0.0, 0.0, -1.0], yaw_rad=0.0), 2.0, landed=True)
    assert world.truth().p_ned[2] < here[2] - 0.3


def test_light_gusts_disturb_the_hover_but_it_holds():
    w = World({"wind_gust_std_mps": 0.3}, seed=2)
    ctrl = MulticopterController()
    sp = TrajectorySetpoint(pos_ned=np.array([0.0, 0.0, -1.5]), yaw_rad=0.0)
    fly(w, ctrl, sp, 5.0)
    hold = fly(w, ctrl, sp, 10.0)
    sigma = hold[:, 1:].std(axis=0)
    cm = sigma * 100
    print(f"hover sigma with 0.3 m/s gusts x/y/z = {cm[0]:.2f} / {cm[1]:.2f} / {cm[2]:.2f} cm")
    assert sigma[0] > 0.002 and sigma[1] > 0.002  # the gusts do push it
    assert np.all(sigma < 0.10)
    w.close()
