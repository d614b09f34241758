"""EKF2-like position/velocity estimator with a delayed-measurement buffer.

What it copies from EKF2 (px4-wire.md §2): prediction from the IMU (specific force rotated into
NED); external vision fused only while EKF2_EV_CTRL asks for it and only once samples arrive
faster than 5 Hz (consecutive gaps < EV_MAX_INTERVAL = 200 ms); each measurement is fused at its
sample time minus its delay parameter (EKF2_EV_DELAY, EKF2_RNG_DELAY) against the state the filter
had *then*, and the filter is propagated forward again from the stored IMU history, so a wrong delay
compares the measurement with the wrong past state and tracking worsens measurably; measurement
variance max(message, param², 0.01²) with an innovation gate; a position reset when the EV
reset_counter changes or fusion starts; height from the reference EKF2_HGT_REF (0 baro, 1 GPS →
baro here, there is no GNSS, 2 range finder, 3 vision); a constant-position pseudo measurement while
nothing aids the horizontal position; horizontal position invalid EKF2_NOAID_TOUT (5 s) after the
last vision fusion.

What it does not: the attitude is not estimated (the simulator hands over the true attitude; EKF2's
attitude is not what the daemon's tests look at), there are no IMU bias states, and the three axes
are separate 2-state filters (position, velocity) because, with the attitude given, they decouple.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EV_MAX_INTERVAL_S = 0.2
EV_STOP_AFTER_S = 1.0
HISTORY_S = 0.6
FAKE_POS_VAR_M2 = 0.5 ** 2
GRAVITY = 9.80665


@dataclass
class EvSample:
    """One external-vision sample already in NED, time in the autopilot's clock."""

    time_s: float
    p_ned: np.ndarray  # NaN components are not fused
    v_ned: np.ndarray | None
    pos_var_m2: np.ndarray
    vel_var: np.ndarray | None
    reset_counter: int = 0
    quality: int = 0


class _Entry:
    """The state after the prediction to `t` and the measurements fused at `t` (kept to replay)."""

    __slots__ = ("t", "p", "v", "p00", "p01", "p11", "a", "dt", "meas")

    def __init__(self, t, p, v, p00, p01, p11, a, dt):
        self.t, self.p, self.v = t, p, v
        self.p00, self.p01, self.p11 = p00, p01, p11
        self.a, self.dt = a, dt
        self.meas: list[tuple] = []


class Ekf:
    def __init__(self, params):
        """`params`: a ParamStore (active values are read; reboot-required ones at construction)."""
        self.params = params
        self.hgt_ref = int(params.get("EKF2_HGT_REF"))
        self.ev_delay_s = params.get("EKF2_EV_DELAY") / 1000.0
        self.rng_delay_s = params.get("EKF2_RNG_DELAY") / 1000.0
        self.acc_var = max(params.get("EKF2_ACC_NOISE"), 0.35) ** 2
        self.t = None
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.p00 = np.full(3, 0.5 ** 2)
        self.p01 = np.zeros(3)
        self.p11 = np.full(3, 0.5 ** 2)
        self.hist: list[_Entry] = []
        self.ev_fusing = False
        self.ev_last_arrival_s: float | None = None
        self.ev_last_fused_s: float | None = None
        self.ev_reset_counter: int | None = None
        self.ev_samples_fused = 0
        self.ev_samples_rejected = 0
        self.rng_origin_m: float | None = None
        self.rng_last_fused_s: float | None = None
        self.baro_last_fused_s: float | None = None
        self.pos_test_ratio = 0.0
        self.hgt_test_ratio = 0.0
        self.fake_pos_xy = np.zeros(2)
        self.pos_resets = 0

    # ---- prediction -------------------------------------------------------------------------
    def predict(self, t_s: float, specific_force_frd: np.ndarray, r_body_to_ned: np.ndarray) -> None:
        a_ned = r_body_to_ned @ np.asarray(specific_force_frd, float) + np.array([0.0, 0.0, GRAVITY])
        if self.t is None:
            self.t = t_s
            self.hist.append(_Entry(t_s, self.p.copy(), self.v.copy(), self.p00.copy(),
                                    self.p01.copy(), self.p11.copy(), a_ned, 0.0))
            return
        dt = t_s - self.t
        if dt <= 0:
            return
        self._propagate(a_ned, dt)
        self.t = t_s
        self.hist.append(_Entry(t_s, self.p.copy(), self.v.copy(), self.p00.copy(),
                                self.p01.copy(), self.p11.copy(), a_ned, dt))
        cut = t_s - HISTORY_S
        while len(self.hist) > 2 and self.hist[1].t < cut:
            self.hist.pop(0)
        if not self.horizontal_aided(t_s):
            # EKF2 fuses a fake position at the last known one while nothing aids the horizontal.
            for axis in (0, 1):
                self._apply_now(("pos", axis, self.fake_pos_xy[axis], FAKE_POS_VAR_M2, None))

    def _propagate(self, a_ned, dt):
        self.p = self.p + self.v * dt + 0.5 * a_ned * dt * dt
        self.v = self.v + a_ned * dt
        q = self.acc_var
        p00, p01, p11 = self.p00, self.p01, self.p11
        self.p00 = p00 + 2 * dt * p01 + dt * dt * p11 + q * dt ** 4 / 4
        self.p01 = p01 + dt * p11 + q * dt ** 3 / 2
        self.p11 = p11 + q * dt * dt + q * dt * 0.05  # a little extra: no bias states

    def _save(self, e: _Entry) -> None:
        e.p, e.v = self.p.copy(), self.v.copy()
        e.p00, e.p01, e.p11 = self.p00.copy(), self.p01.copy(), self.p11.copy()

    def _apply(self, m: tuple):
        """One measurement: ("pos"|"vel", axis, z, var, gate) or ("reset", axis, z, var, None)."""
        kind, axis, z, var, gate = m
        if kind == "reset":
            self.p[axis] = z
            self.p00[axis] = var
            self.p01[axis] = 0.0
            return 0.0, True
        if kind == "posxy":
            # EKF2 gates the horizontal position as one: either axis failing rejects both
            ratio = max((z[a] - self.p[a]) ** 2 / (gate * gate * (self.p00[a] + var[a])) for a in (0, 1))
            if ratio > 1.0:
                return ratio, False
            for a in (0, 1):
                self._update_pos(a, z[a], var[a], None)
            return ratio, True
        if kind == "pos":
            return self._update_pos(axis, z, var, gate)
        return self._update_vel(axis, z, var, gate)

    def _apply_now(self, m: tuple):
        """Fuse at the newest state, and remember it so a later rewind replays it."""
        r = self._apply(m)
        e = self.hist[-1]
        e.meas.append(m)
        self._save(e)
        return r

    # ---- delayed fusion ---------------------------------------------------------------------
    def _rewind(self, t_m: float) -> int | None:
        """Load the state at the newest history entry not after t_m; its index, or None."""
        if not self.hist or t_m < self.hist[0].t:
            return None
        k = len(self.hist) - 1
        while k > 0 and self.hist[k].t > t_m:
            k -= 1
        e = self.hist[k]
        self.p, self.v = e.p.copy(), e.v.copy()
        self.p00, self.p01, self.p11 = e.p00.copy(), e.p01.copy(), e.p11.copy()
        return k

    def _fuse_at(self, t_m: float, meas: list[tuple]):
        """Fuse measurements taken at t_m against the state the filter had then, then propagate
        forward again, re-fusing everything fused since; per-measurement (ratio, ok), or None if
        t_m is older than the buffer."""
        k = self._rewind(min(t_m, self.t))
        if k is None:
            return None
        results = [self._apply(m) for m in meas]
        self.hist[k].meas.extend(meas)
        self._save(self.hist[k])
        for e in self.hist[k + 1:]:
            self._propagate(e.a, e.dt)
            for m in e.meas:
                self._apply(m)
            self._save(e)
        return results

    def _update_pos(self, axis, z, var, gate):
        s = self.p00[axis] + var
        innov = z - self.p[axis]
        ratio = innov * innov / (gate * gate * s) if gate else 0.0
        if gate and ratio > 1.0:
            return ratio, False
        k0, k1 = self.p00[axis] / s, self.p01[axis] / s
        self.p[axis] += k0 * innov
        self.v[axis] += k1 * innov
        p00, p01, p11 = self.p00[axis], self.p01[axis], self.p11[axis]
        self.p00[axis] = (1 - k0) * p00
        self.p01[axis] = (1 - k0) * p01
        self.p11[axis] = p11 - k1 * p01
        return ratio, True

    def _update_vel(self, axis, z, var, gate):
        s = self.p11[axis] + var
        innov = z - self.v[axis]
        ratio = innov * innov / (gate * gate * s) if gate else 0.0
        if gate and ratio > 1.0:
            return ratio, False
        k0, k1 = self.p01[axis] / s, self.p11[axis] / s
        self.p[axis] += k0 * innov
        self.v[axis] += k1 * innov
        p00, p01, p11 = self.p00[axis], self.p01[axis], self.p11[axis]
        self.p00[axis] = p00 - k0 * p01
        self.p01[axis] = p01 - k0 * p11
        self.p11[axis] = p11 - k1 * p11
        return ratio, True

    # ---- external vision --------------------------------------------------------------------
    def fuse_ev(self, sample: EvSample, arrival_s: float) -> bool:
        """Offer one EV sample (its time_s is the timesync'd sample time); True if fused."""
        ev_ctrl = int(self.params.get("EKF2_EV_CTRL"))
        prev_arrival = self.ev_last_arrival_s
        self.ev_last_arrival_s = arrival_s
        if ev_ctrl & 0b111 == 0 or self.t is None:
            self.ev_fusing = False
            return False
        qmin = int(self.params.get("EKF2_EV_QMIN"))
        if qmin > 0 and sample.quality < qmin:
            return False
        # Fusion starts, and goes on, only while samples come faster than 5 Hz (EV_MAX_INTERVAL,
        # strict): EKF2's "newest sample recent" condition, checked on every sample.
        if prev_arrival is None or arrival_s - prev_arrival >= EV_MAX_INTERVAL_S - 1e-9:
            self.ev_fusing = False
            return False
        t_m = sample.time_s - self.ev_delay_s
        noise_md = int(self.params.get("EKF2_EV_NOISE_MD"))
        evp = max(self.params.get("EKF2_EVP_NOISE"), 0.01)
        evv = max(self.params.get("EKF2_EVV_NOISE"), 0.01)

        def var_of(msg_var, param_sd):
            v = np.full(3, param_sd ** 2)
            if noise_md == 0 and msg_var is not None:
                mv = np.where(np.isfinite(msg_var), msg_var, 0.0)
                v = np.maximum(mv, v)
            return np.maximum(v, 0.01 ** 2)

        pos_var = var_of(sample.pos_var_m2, evp)
        # a fresh start resets the position to EV; a one-sample gap within a running fusion does not
        starting = not self.ev_fusing and (self.ev_last_fused_s is None
                                           or arrival_s - self.ev_last_fused_s > EV_STOP_AFTER_S)
        reset = starting or (self.ev_reset_counter is not None and sample.reset_counter != self.ev_reset_counter)
        gate = max(self.params.get("EKF2_EVP_GATE"), 1.0)
        p = sample.p_ned
        meas = []
        if ev_ctrl & 1 and math.isfinite(p[0]) and math.isfinite(p[1]):
            if reset:
                meas += [("reset", 0, p[0], pos_var[0], None), ("reset", 1, p[1], pos_var[1], None)]
            else:
                meas.append(("posxy", None, (p[0], p[1]), (pos_var[0], pos_var[1]), gate))
        if (ev_ctrl & 2 or self.hgt_ref == 3) and math.isfinite(p[2]):
            meas.append(("reset" if reset else "pos", 2, p[2], pos_var[2], gate))
        if ev_ctrl & 4 and sample.v_ned is not None:
            vel_var = var_of(sample.vel_var, evv)
            vgate = max(self.params.get("EKF2_EVV_GATE"), 1.0)
            meas += [("vel", a, sample.v_ned[a], vel_var[a], vgate) for a in range(3) if math.isfinite(sample.v_ned[a])]
        results = self._fuse_at(t_m, meas) if meas else []
        if results is None:
            self.ev_samples_rejected += 1
            return False
        self.ev_reset_counter = sample.reset_counter
        for m, (ratio, _) in zip(meas, results):
            if m[0] == "posxy":
                self.pos_test_ratio = ratio
        fused = any(ok for _, ok in results)
        if reset and fused:
            self.pos_resets += 1
        if fused:
            self.ev_fusing = True
            self.ev_samples_fused += 1
            if ev_ctrl & 1 and any(ok for m, (_, ok) in zip(meas, results) if m[1] in (0, 1, None)):
                self.ev_last_fused_s = arrival_s
        else:
            self.ev_samples_rejected += 1
        return fused

    # ---- height -----------------------------------------------------------------------------
    def fuse_range(self, t_s: float, range_m: float | None, r_body_to_ned: np.ndarray) -> bool:
        if range_m is None or not math.isfinite(range_m) or self.t is None:
            return False
        rng_ctrl = int(self.params.get("EKF2_RNG_CTRL"))
        if rng_ctrl == 0 and self.hgt_ref != 2:
            return False
        cos_tilt = float(r_body_to_ned[2, 2])
        if cos_tilt < 0.7:
            return False
        height = range_m * cos_tilt
        if self.rng_origin_m is None:
            self.rng_origin_m = height + self.p[2]
            self.rng_last_fused_s = t_s
            return True
        if self.hgt_ref != 2 and rng_ctrl == 1:
            hmax = self.params.get("EKF2_RNG_A_HMAX")
            vmax = self.params.get("EKF2_RNG_A_VMAX")
            if height > hmax or float(np.hypot(self.v[0], self.v[1])) > vmax:
                return False
        noise = max(self.params.get("EKF2_RNG_NOISE"), 0.01)
        var = noise ** 2 + (0.01 * height) ** 2
        gate = max(self.params.get("EKF2_RNG_GATE"), 1.0)
        results = self._fuse_at(t_s - self.rng_delay_s, [("pos", 2, self.rng_origin_m - height, var, gate)])
        if results is None:
            return False
        ratio, ok = results[0]
        self.hgt_test_ratio = ratio
        if ok:
            self.rng_last_fused_s = t_s
        return ok

    def fuse_baro(self, t_s: float, alt_m: float) -> bool:
        """Baro height: the reference for HGT_REF 0/1, the fallback while the range finder is out."""
        if self.t is None:
            return False
        rng_fresh = self.rng_last_fused_s is not None and t_s - self.rng_last_fused_s < 1.0
        ev_hgt = self.hgt_ref == 3 and self.ev_fusing
        if (self.hgt_ref == 2 and rng_fresh) or ev_hgt:
            return False
        noise = max(self.params.get("EKF2_BARO_NOISE"), 0.01)
        _, ok = self._apply_now(("pos", 2, -alt_m, noise ** 2, 5.0))
        if ok:
            self.baro_last_fused_s = t_s
        return ok

    # ---- status -----------------------------------------------------------------------------
    def horizontal_aided(self, t_s: float) -> bool:
        return self.ev_last_fused_s is not None and t_s - self.ev_last_fused_s < EV_STOP_AFTER_S

    def xy_valid(self, t_s: float) -> bool:
        tout_s = self.params.get("EKF2_NOAID_TOUT") / 1e6
        return self.ev_last_fused_s is not None and t_s - self.ev_last_fused_s < tout_s

    def z_valid(self, t_s: float) -> bool:
        last = max(self.rng_last_fused_s or -1e9, self.baro_last_fused_s or -1e9,
                   self.ev_last_fused_s or -1e9)
        return t_s - last < 5.0

    def step_time(self, t_s: float) -> None:
        """Housekeeping once per predict: stop EV fusion after a gap, remember the fake position."""
        if self.ev_fusing and (self.ev_last_arrival_s is None or t_s - self.ev_last_arrival_s > EV_STOP_AFTER_S):
            self.ev_fusing = False
        if self.horizontal_aided(t_s):
            self.fake_pos_xy = self.p[:2].copy()

    def dist_bottom_m(self) -> float | None:
        if self.rng_origin_m is None:
            return None
        return self.rng_origin_m - self.p[2]

    def pos_std_m(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.p00, 0.0))

    def vel_std_mps(self) -> np.ndarray:
        return np.sqrt(np.maximum(self.p11, 0.0))
