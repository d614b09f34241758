"""Benchmark (not a test): cost of the PX4 stand-in and of one simulator tick, median and p99.

    .venv/bin/python sitl/tests/bench_px4_standin.py

Prints the per-tick cost of the autopilot core at 250 Hz (EKF predict + commander + streams) and
of one whole 500 Hz physics step of the simulator (world, controller, autopilot, VIO), and the
share of one core that real time needs.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from aerograsp_sitl.px4.autopilot import Autopilot  # noqa: E402
from aerograsp_sitl.scenario import default_scenario  # noqa: E402


def stats(name: str, samples_s: list[float], rate_hz: float) -> None:
    a = np.array(samples_s) * 1e6
    med, p99 = np.median(a), np.percentile(a, 99)
    print(f"{name:34s} median {med:7.1f} µs  p99 {p99:7.1f} µs  -> {med * rate_hz / 1e4:5.1f} % of a core at {rate_hz:.0f} Hz")


def bench_autopilot(n: int = 5000) -> None:
    ap = Autopilot(default_scenario().params)
    out = []
    for k in range(n):
        t = k * 0.004
        t0 = time.perf_counter()
        ap.on_imu(t, [0, 0, -9.80665], [0, 0, 0], [1, 0, 0, 0])
        if k % 25 == 0:
            ap.on_range(t, 0.3)
        ap.control(t, 0.0)
        ap.poll(t)
        out.append(time.perf_counter() - t0)
    stats("autopilot tick (250 Hz)", out[100:], 250)


def bench_sim_step(n: int = 3000) -> None:
    from aerograsp_sitl.sim import Sim

    sim = Sim(default_scenario(), ("127.0.0.1", 0), ("127.0.0.1", 9), ("127.0.0.1", 9), camera_port=None)
    out = []
    try:
        for _ in range(n):
            t0 = time.perf_counter()
            sim._physics_step()
            sim._io()
            out.append(time.perf_counter() - t0)
    finally:
        sim.close()
    stats("simulator physics step (500 Hz)", out[100:], 500)


if __name__ == "__main__":
    bench_autopilot()
    bench_sim_step()
