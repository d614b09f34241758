"""Sensor stand-in tests: VIO rate, latency, noise, drift, resets and frames; the TFmini's
latency and limits. All sans-IO: time is stepped by hand."""

import math

import numpy as np
import pytest

from aerograsp_sitl.sensors import RangeFinder, VioStandIn
from aerograsp_sitl.world import Truth, q_frd_ned_to_flu_enu


def _truth(t, p_ned=(1.0, 2.0, -1.5), v_ned=(0.0, 0.0, 0.0), yaw=0.0):
    return Truth(time_s=t, p_ned=np.array(p_ned, float), v_ned=np.array(v_ned, float),
                 q_body_to_ned=np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]),
                 omega_frd=np.zeros(3), specific_force_frd=np.array([0, 0, -9.8]),
                 on_ground=False, tilt_rad=0.0, crashed=False)


def _run(vio, duration_s, truth_fn, dt=0.004):
    out = []
    t = 0.0
    while t <= duration_s + 1e-9:
        for s in vio.update(t, truth_fn(t)):
            out.append((t, s))
        t += dt
    return out


def test_vio_is_10_hz_140_ms_late_and_enu():
    vio = VioStandIn(seed=1, drift_mps=0.0)
    got = _run(vio, 5.0, lambda t: _truth(t, yaw=0.5))
    stamps = np.array([s.stamp_s for _, s in got])
    assert 48 <= len(got) <= 50
    assert np.allclose(np.diff(stamps), 0.1)
    lat = np.array([t - s.stamp_s for t, s in got])
    assert np.all(lat >= 0.14 - 1e-9) and np.all(lat < 0.14 + 0.0041)
    p = np.array([s.p_enu for _, s in got])
    assert np.allclose(p.mean(axis=0), [2.0, 1.0, 1.5], atol=0.005)  # east 2, north 1, up 1.5
    assert 0.005 < p.std(axis=0).mean() < 0.02  # ~1 cm noise
    q_expected = q_frd_ned_to_flu_enu([math.cos(0.25), 0, 0, math.sin(0.25)])
    q = got[-1][1].q_flu_to_enu
    assert abs(abs(float(np.dot(q, q_expected))) - 1.0) < 1e-3


def test_vio_stamps_the_capture_time_of_a_moving_truth():
    vio = VioStandIn(seed=2, noise_m=0.0, drift_mps=0.0)
    got = _run(vio, 3.0, lambda t: _truth(t, p_ned=(t, 0.0, -1.0), v_ned=(1.0, 0, 0)))
    for _, s in got:
        assert abs(s.p_enu[1] - s.stamp_s) < 1e-9  # north = the truth at the capture time


def test_vio_drift_is_a_slow_random_walk_and_seeded():
    a = _run(VioStandIn(seed=3, noise_m=0.0, drift_mps=0.01), 60.0, lambda t: _truth(t))
    b = _run(VioStandIn(seed=3, noise_m=0.0, drift_mps=0.01), 60.0, lambda t: _truth(t))
    pa = np.array([s.p_enu for _, s in a])
    pb = np.array([s.p_enu for _, s in b])
    assert np.array_equal(pa, pb)
    err = np.linalg.norm(pa - [2.0, 1.0, 1.5], axis=1)
    assert err[-1] < 0.2  # slow: a few cm a minute
    assert np.abs(np.diff(pa, axis=0)).max() < 0.02  # no jumps without resets


def test_vio_reset_bumps_the_counter_and_jumps():
    got = _run(VioStandIn(seed=4, noise_m=0.0, drift_mps=0.0, reset_prob=0.05), 30.0,
               lambda t: _truth(t))
    counters = np.array([s.reset_counter for _, s in got])
    p = np.array([s.p_enu for _, s in got])
    jumps = np.flatnonzero(np.diff(counters))
    assert len(jumps) >= 3
    for j in jumps:
        assert np.linalg.norm(p[j + 1] - p[j]) > 0.5


def test_vio_rejects_bad_settings():
    with pytest.raises(ValueError, match="reset_prob"):
        VioStandIn(reset_prob=2.0)
    with pytest.raises(ValueError, match="rate_hz"):
        VioStandIn(rate_hz=0.0)


def test_rangefinder_latency_rate_noise_and_limits():
    rf = RangeFinder(seed=0)
    h = {"m": 1.0}
    readings = []
    t = 0.0
    calls = {"n": 0}

    def measure():
        calls["n"] += 1
        return h["m"]

    while t < 2.0:
        if abs(t - 1.0) < 1e-9:
            h["m"] = 2.0
        readings.append((t, rf.update(t, measure)))
        t = round(t + 0.002, 6)
    assert 195 <= calls["n"] <= 205  # 100 Hz whatever the caller's rate
    assert readings[5][1] is None  # nothing delivered in the first 30 ms
    first_2m = next(t for t, r in readings if r is not None and r > 1.5)
    assert 1.029 <= first_2m <= 1.042  # 30 ms late
    vals = np.array([r for t, r in readings if 0.5 < t < 1.0])
    assert 0.005 < vals.std() < 0.03
    rf2 = RangeFinder(seed=0, noise_m=0.0)
    assert rf2.update(0.0, lambda: 20.0) is None
    assert rf2.update(0.05, lambda: 0.05) is None  # both out of range (0.1-12 m)
    assert rf2.update(0.1, lambda: None) is None
