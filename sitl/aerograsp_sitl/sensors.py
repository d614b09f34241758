"""Sensor stand-ins with the paper's rates and latencies: VIO (VINS-mono) and the TFmini.

Why: the daemon's delay estimation and PX4's EKF tuning (EKF2_EV_DELAY 140 ms, rangefinder height)
are only tested if the simulated sensors are late, noisy and drifting the way the real ones are.

* ``VioStandIn``: captures the truth at 10 Hz, adds ~1 cm white position noise, a slow random-walk
  drift, (optionally) outliers and resets, and delivers each sample ``latency_s`` (0.14 s, the
  paper's measurement) plus a uniform jitter after its capture, in capture order. Its output is in
  *its own* frame, as a real VIO's is: VINS-mono's odometry frame starts wherever it was initialised,
  gravity-aligned but with an arbitrary heading, so the frame has an origin (``frame_origin_ned_m``,
  world NED) and a heading offset (``frame_yaw_deg``, the VIO frame's x axis from world east,
  counter-clockwise seen from above) against the world. Output is ENU/FLU in that frame, the paper's
  and ROS's convention, converted by world.py's one conversion. Deterministic for a seed.
* ``RangeFinder``: TFmini-like: 100 Hz, 0.1–12 m, ~1.5 cm noise, 30 ms total latency (the paper).

Both are sans-IO: time is passed in; nothing here reads a clock.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from .world import Truth, ned_to_enu, q_frd_ned_to_flu_enu, quat_mul


@dataclass(frozen=True)
class VioSample:
    """One VIO pose, as the VIO process would publish it."""

    stamp_s: float  # capture time (simulation time)
    p_enu: np.ndarray
    q_flu_to_enu: np.ndarray  # (w, x, y, z)
    v_enu: np.ndarray
    reset_counter: int


class VioStandIn:
    """VINS-mono stand-in: 10 Hz, noisy, drifting, late, sometimes reset."""

    def __init__(self, rate_hz: float = 10.0, latency_s: float = 0.14, noise_m: float = 0.01,
                 drift_mps: float = 0.002, reset_prob: float = 0.0, seed: int = 0,
                 noise_rad: float = 0.003, noise_mps: float = 0.02, reset_jump_m: float = 0.8,
                 frame_origin_ned_m=(0.0, 0.0, 0.0), frame_yaw_deg: float = 0.0, jitter_ms: float = 0.0,
                 outlier_prob: float = 0.0, outlier_m: float = 0.5):
        if not rate_hz > 0.0:
            raise ValueError(f"vio: rate_hz must be > 0, got {rate_hz}")
        if not latency_s >= 0.0:
            raise ValueError(f"vio: latency_s must be >= 0, got {latency_s}")
        if not 0.0 <= reset_prob <= 1.0:
            raise ValueError(f"vio: reset_prob must be in [0, 1], got {reset_prob}")
        self.period_s = 1.0 / rate_hz
        self.latency_s = latency_s
        self.noise_m = noise_m
        self.noise_rad = noise_rad
        self.noise_mps = noise_mps
        self.drift_mps = drift_mps
        self.reset_prob = reset_prob
        self.reset_jump_m = reset_jump_m
        self._rng = np.random.default_rng(seed)
        self._next_capture_s: Optional[float] = None
        self._pending: collections.deque[tuple[float, VioSample]] = collections.deque()
        self._drift_enu = np.zeros(3)
        self._offset_enu = np.zeros(3)  # the frame jump of past resets
        self.reset_counter = 0
        if not jitter_ms >= 0.0:
            raise ValueError(f"vio: jitter_ms must be >= 0, got {jitter_ms}")
        if not 0.0 <= outlier_prob <= 1.0:
            raise ValueError(f"vio: outlier_prob must be in [0, 1], got {outlier_prob}")
        self.jitter_s = jitter_ms / 1000.0
        self.outlier_prob = outlier_prob
        self.outlier_m = outlier_m
        self.frame_origin_enu = ned_to_enu(np.asarray(frame_origin_ned_m, float))
        yaw = math.radians(frame_yaw_deg)
        c, s_ = math.cos(yaw), math.sin(yaw)
        # world ENU → VIO ENU: rotate by -yaw about up
        self.r_world_to_vio = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]])
        self.q_world_to_vio = np.array([math.cos(yaw / 2), 0.0, 0.0, -math.sin(yaw / 2)])
        self._last_delivery_s = -math.inf
        self.outliers = 0

    @property
    def drift_enu(self) -> np.ndarray:
        """The VIO's error now, without its white noise: drift plus the jumps of past resets."""
        return self._drift_enu + self._offset_enu

    def world_to_vio_enu(self, p_world_enu) -> np.ndarray:
        """A world ENU position in the VIO's frame (without the drift and resets)."""
        return self.r_world_to_vio @ (np.asarray(p_world_enu, float) - self.frame_origin_enu)

    def update(self, t_s: float, truth: Truth) -> list[VioSample]:
        """Capture if a capture is due at ``t_s``, and return the samples now delivered."""
        if self._next_capture_s is None:
            self._next_capture_s = t_s
        while t_s + 1e-9 >= self._next_capture_s:
            self._capture(self._next_capture_s, truth)
            self._next_capture_s += self.period_s
        out = []
        while self._pending and self._pending[0][0] <= t_s + 1e-9:
            out.append(self._pending.popleft()[1])
        return out

    def _capture(self, stamp_s: float, truth: Truth) -> None:
        rng = self._rng
        # the drift is a random walk whose rate scale is drift_mps
        self._drift_enu += self.drift_mps * math.sqrt(self.period_s) * rng.standard_normal(3)
        if self.reset_prob > 0.0 and rng.random() < self.reset_prob:
            self.reset_counter = (self.reset_counter + 1) % 256
            direction = rng.standard_normal(3)
            direction[2] *= 0.2
            direction /= max(np.linalg.norm(direction), 1e-9)
            self._offset_enu = self._offset_enu + self.reset_jump_m * direction
        p_enu = (self.world_to_vio_enu(ned_to_enu(truth.p_ned)) + self._drift_enu + self._offset_enu
                 + self.noise_m * rng.standard_normal(3))
        if self.outlier_prob > 0.0 and rng.random() < self.outlier_prob:
            self.outliers += 1
            p_enu = p_enu + self.outlier_m * rng.standard_normal(3)
        v_enu = self.r_world_to_vio @ ned_to_enu(truth.v_ned) + self.noise_mps * rng.standard_normal(3)
        dq = np.concatenate(([1.0], 0.5 * self.noise_rad * rng.standard_normal(3)))
        q = quat_mul(quat_mul(self.q_world_to_vio, q_frd_ned_to_flu_enu(truth.q_body_to_ned)), dq)
        q = q / np.linalg.norm(q)
        if q[0] < 0.0:
            q = -q
        sample = VioSample(stamp_s=stamp_s, p_enu=p_enu, q_flu_to_enu=q, v_enu=v_enu,
                           reset_counter=self.reset_counter)
        delivery = stamp_s + self.latency_s
        if self.jitter_s > 0.0:
            delivery += self.jitter_s * float(rng.random())
        # a VIO publishes in capture order: jitter delays a sample, it never reorders them
        delivery = max(delivery, self._last_delivery_s)
        self._last_delivery_s = delivery
        self._pending.append((delivery, sample))


class RangeFinder:
    """TFmini-like downward rangefinder with a sample rate, noise, limits and latency.

    ``update(t_s, measure)`` calls ``measure()`` (the true range, or None when nothing is hit) only
    when a sample is due, and returns the newest reading whose delivery time has come (None when out
    of range or before the first delivery).
    """

    def __init__(self, rate_hz: float = 100.0, latency_s: float = 0.03, noise_m: float = 0.015,
                 min_m: float = 0.1, max_m: float = 12.0, seed: int = 0):
        if not rate_hz > 0.0:
            raise ValueError(f"rangefinder: rate_hz must be > 0, got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        self.latency_s = latency_s
        self.noise_m = noise_m
        self.min_m = min_m
        self.max_m = max_m
        self._seed = seed
        self.reset()

    def reset(self) -> None:
        """Forget all samples (a fresh sensor with the same seed)."""
        self._rng = np.random.default_rng(self._seed)
        self._next_s: Optional[float] = None
        self._pending: collections.deque[tuple[float, Optional[float]]] = collections.deque()
        self.latest_m: Optional[float] = None
        self.latest_stamp_s: Optional[float] = None

    def update(self, t_s: float, measure: Callable[[], Optional[float]]) -> Optional[float]:
        if self._next_s is None:
            self._next_s = t_s
        if t_s + 1e-9 >= self._next_s:
            true_m = measure()
            reading: Optional[float] = None
            if true_m is not None and math.isfinite(true_m):
                noisy = true_m + self.noise_m * float(self._rng.standard_normal())
                if self.min_m <= noisy <= self.max_m:
                    reading = noisy
            self._pending.append((t_s + self.latency_s, reading))
            # catch up without piling samples if the caller skipped time
            self._next_s = max(self._next_s + self.period_s, t_s)
        while self._pending and self._pending[0][0] <= t_s + 1e-9:
            deliver_s, self.latest_m = self._pending.popleft()
            self.latest_stamp_s = deliver_s - self.latency_s
        return self.latest_m
