"""The EKF2-like estimator, sans-IO: the delayed-measurement buffer makes EKF2_EV_DELAY matter, EV
fusion needs > 5 Hz and the EKF2_EV_CTRL bits, the position lapses 5 s after the last sample."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aerograsp_sitl.px4.ekf import Ekf, EvSample
from aerograsp_sitl.px4.params import ParamStore

G = 9.80665
LEVEL = np.eye(3)


def fly(ev_delay_ms: float, vio_latency_s: float = 0.14, vio_hz: float = 10.0, seed: int = 3,
        duration_s: float = 20.0, ev_ctrl: int = 3):
    """A figure-eight at up to ~1.9 m/s with a late, noisy 10 Hz VIO; the position RMS error (m)."""
    params = ParamStore({"EKF2_EV_CTRL": ev_ctrl, "EKF2_EV_DELAY": ev_delay_ms, "EKF2_HGT_REF": 3})
    ekf = Ekf(params)
    rng = np.random.default_rng(seed)
    a_amp, w = 1.0, 2 * math.pi * 0.3
    dt = 0.004
    pending = []
    next_capture = 0.0
    errs = []
    for k in range(int(duration_s / dt)):
        t = k * dt
        p = np.array([a_amp * math.sin(w * t), a_amp * math.sin(2 * w * t) / 2, -1.5])
        acc = np.array([-a_amp * w * w * math.sin(w * t), -2 * a_amp * w * w * math.sin(2 * w * t), 0.0])
        f_frd = acc - np.array([0, 0, G]) + 0.05 * rng.standard_normal(3)
        ekf.predict(t, f_frd, LEVEL)
        ekf.step_time(t)
        if t >= next_capture:
            next_capture += 1.0 / vio_hz
            pending.append((t + vio_latency_s, p + 0.01 * rng.standard_normal(3)))
        while pending and pending[0][0] <= t:
            _, p_meas = pending.pop(0)
            # before timesync converges PX4 stamps a sample with its arrival time
            ekf.fuse_ev(EvSample(t, p_meas, None, np.full(3, 1e-4), None), t)
        if t > 5.0:
            errs.append(np.linalg.norm(ekf.p[:2] - p[:2]))
    return float(np.sqrt(np.mean(np.square(errs)))), ekf


def test_right_ev_delay_tracks_better_than_zero():
    rms_right, _ = fly(140.0)
    rms_zero, _ = fly(0.0)
    assert rms_right < 0.06, f"with EKF2_EV_DELAY = latency the error is {rms_right:.3f} m"
    assert rms_zero > 2.0 * rms_right, f"delay 0: {rms_zero:.3f} m vs right delay {rms_right:.3f} m"


def test_wrong_delay_in_the_other_direction_also_worse():
    rms_right, _ = fly(140.0)
    rms_over, _ = fly(280.0)
    assert rms_over > 1.5 * rms_right


def test_ev_at_5hz_or_less_never_fuses():
    _, ekf = fly(140.0, vio_hz=4.5, duration_s=6.0)
    assert ekf.ev_samples_fused == 0 and not ekf.xy_valid(6.0)


def test_ev_needs_ev_ctrl_bits():
    _, ekf = fly(140.0, duration_s=6.0, ev_ctrl=0)
    assert ekf.ev_samples_fused == 0 and not ekf.xy_valid(6.0)
    _, ekf = fly(140.0, duration_s=6.0, ev_ctrl=8)  # yaw only: no position fusion
    assert not ekf.xy_valid(6.0)


def test_position_invalid_5s_after_last_vision():
    _, ekf = fly(140.0, duration_s=6.0)
    t_last = ekf.ev_last_fused_s
    assert ekf.xy_valid(t_last + 4.9)
    assert not ekf.xy_valid(t_last + 5.1)


def test_reboot_required_params_wait_for_reboot():
    params = ParamStore({"EKF2_EV_DELAY": 0.0})
    params.set_local("EKF2_EV_DELAY", 140.0)
    assert Ekf(params).ev_delay_s == 0.0, "EKF2_EV_DELAY is reboot_required"
    params.reboot()
    assert Ekf(params).ev_delay_s == pytest.approx(0.14)


def _hovering_ekf(ev_ctrl=1):
    params = ParamStore({"EKF2_EV_CTRL": ev_ctrl, "EKF2_EV_DELAY": 0.0})
    ekf = Ekf(params)
    t = 0.0
    for k in range(750):  # 3 s at 250 Hz, vision at 20 Hz at the origin
        t = k * 0.004
        ekf.predict(t, np.array([0, 0, -G]), LEVEL)
        ekf.step_time(t)
        if k % 12 == 0:
            ekf.fuse_ev(EvSample(t, np.zeros(3), None, np.full(3, 1e-4), None, reset_counter=0), t)
    return ekf, t


def test_vio_jump_is_gated_unless_reset_counter_changes():
    """A 0.8 m jump without a reset_counter change fails the innovation gate; with one, EKF2 resets."""
    ekf, t = _hovering_ekf()
    jump = np.array([0.8, 0.0, 0.0])
    t += 0.05
    ekf.predict(t, np.array([0, 0, -G]), LEVEL)
    ekf.fuse_ev(EvSample(t, jump, None, np.full(3, 1e-4), None, reset_counter=0), t)
    assert abs(ekf.p[0]) < 0.05, "the jump must fail the innovation gate"
    t += 0.05
    ekf.predict(t, np.array([0, 0, -G]), LEVEL)
    assert ekf.fuse_ev(EvSample(t, jump, None, np.full(3, 1e-4), None, reset_counter=1), t)
    assert ekf.p[0] == pytest.approx(0.8, abs=0.02)
