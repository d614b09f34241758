"""Benchmark (not a test): wall-clock cost of one physics step of World, alone and with the
controller at 250 Hz, and of one camera frame. Prints median and p99.

    cd sitl && ../.venv/bin/python tests/bench_vehicle_step.py
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere without install

from aerograsp_sitl.controller import ControlState, MulticopterController, TrajectorySetpoint
from aerograsp_sitl.world import World


def _stats(samples_us):
    a = np.asarray(samples_us)
    return f"median {np.median(a):7.1f} us   p99 {np.percentile(a, 99):7.1f} us   (n={a.size})"


def main():
    w = World({}, seed=0)
    c = MulticopterController()
    sp = TrajectorySetpoint(pos_ned=np.array([0.0, 0.0, -1.5]), yaw_rad=0.0)
    cmd = np.zeros(6)
    loop, phys, ctrl = [], [], []
    for k in range(10000):  # 20 s of sim time: take-off and hover
        t0 = time.perf_counter()
        if k % 2 == 0:
            t = w.truth()
            est = ControlState(t.p_ned, t.v_ned, t.q_body_to_ned, t.omega_frd)
            t1 = time.perf_counter()
            cmd = c.update(0.004, est, sp, True, False)
            ctrl.append((time.perf_counter() - t1) * 1e6)
        t2 = time.perf_counter()
        w.step(cmd)
        t3 = time.perf_counter()
        phys.append((t3 - t2) * 1e6)
        loop.append((t3 - t0) * 1e6)
    print(f"World.step                  {_stats(phys[1000:])}")
    print(f"controller.update (250 Hz)  {_stats(ctrl[500:])}")
    print(f"step + truth + ctrl / step  {_stats(loop[1000:])}")
    real_time = 2000.0 / np.mean(loop[1000:])
    print(f"-> {real_time:.1f}x real time")
    renders = []
    for _ in range(10):
        t0 = time.perf_counter()
        w.render_rgbd()
        renders.append((time.perf_counter() - t0) * 1e3)
    r = np.asarray(renders[1:])
    print(f"render_rgbd 424x240         median {np.median(r):7.1f} ms   max {r.max():7.1f} ms")
    w.close()


if __name__ == "__main__":
    main()
