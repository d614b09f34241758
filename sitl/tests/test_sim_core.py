"""The stand-in simulator loop's core, stepped by hand (no wall clock): the same seed gives the same
flight, and the VIO goes out as ODOMETRY (its own gravity-aligned frame, LOCAL_FLU, estimator_type
VIO) to the configured port."""

from __future__ import annotations

import socket

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from aerograsp_sitl.scenario import default_scenario
from aerograsp_sitl.sim import Sim


def make_sim(vio_port: int = 9) -> Sim:
    return Sim(default_scenario(), ("127.0.0.1", 0), ("127.0.0.1", 9), ("127.0.0.1", vio_port), camera_port=None)


def feed_vio_to_autopilot(sim: Sim) -> None:
    """Play the daemon in-process: each VIO sample also goes to the autopilot as NED ODOMETRY."""
    mav = mavlink.MAVLink(None, 1, 191)

    def vio(t, truth):
        for s in sim.vio.update(t, truth):
            p = s.p_enu
            nan = [float("nan")] * 21
            sim.ap.handle(mav.odometry_encode(int(s.stamp_s * 1e6), 1, 12, p[1], p[0], -p[2], [1, 0, 0, 0],
                                              0, 0, 0, 0, 0, 0, nan, nan, s.reset_counter, 3, 100), t)
    sim._vio = vio


def run_steps(sim: Sim, n: int) -> np.ndarray:
    feed_vio_to_autopilot(sim)
    for _ in range(500):  # 1 s on the ground: the estimate becomes valid
        sim._physics_step()
    # armed in AUTO.TAKEOFF so the controller, EKF and commander all act
    sim.ap.commander.takeoff_alt_m = 1.0
    t = sim.world.time_s
    est = sim.ap.estimate(t)
    assert est.xy_valid
    assert sim.ap.commander.set_mode((4, 2), t, est) == 0
    assert sim.ap.commander.arm(t, est, force=False) == 0
    out = []
    for _ in range(n):
        sim._physics_step()
        out.append(np.concatenate([sim.world.truth().p_ned, sim.ap.ekf.p]))
    return np.array(out)


def test_same_seed_same_flight():
    a, b = make_sim(), make_sim()
    try:
        ra, rb = run_steps(a, 1500), run_steps(b, 1500)
    finally:
        a.close()
        b.close()
    assert np.array_equal(ra, rb), "the core loop must be deterministic for a seed"
    assert ra[-1, 2] < ra[0, 2] - 0.3, "it took off (NED z decreased)"


def test_vio_goes_out_as_enu_odometry():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    sim = make_sim(rx.getsockname()[1])
    try:
        for _ in range(200):  # 0.4 s: past the first capture + 140 ms latency
            sim._physics_step()
        data, _ = rx.recvfrom(65535)
    finally:
        sim.close()
        rx.close()
    mav = mavlink.MAVLink(None)
    (m,) = mav.parse_buffer(data)
    assert m.get_type() == "ODOMETRY" and m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VIO
    assert m.frame_id == mavlink.MAV_FRAME_LOCAL_FLU and m.child_frame_id == mavlink.MAV_FRAME_LOCAL_FLU
    assert m.get_srcComponent() == 197
    truth = sim.world.truth()
    assert m.z == pytest.approx(-truth.p_ned[2], abs=0.1), "ENU z is up"
