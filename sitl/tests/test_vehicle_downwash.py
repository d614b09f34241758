"""Downwash model tests: the radial profile has the paper's shape, the jet keeps its momentum
flux and widens with depth, outwash appears near the ground, ground effect is a small gain, and
the world applies the flow to the bottle only when the vehicle is above it."""

import math

import mujoco
import numpy as np

from aerograsp_sitl import downwash as dw
from aerograsp_sitl.world import World

T_HOVER = 4.08 * 9.80665


def test_hover_induced_velocity_is_momentum_theory():
    v = dw.hover_induced_velocity_mps(T_HOVER / 6)
    assert abs(v - 7.3) < 0.1  # vehicle.md §5
    assert dw.hover_induced_velocity_mps(0.0) == 0.0


def test_profile_is_weak_at_the_hub_peaks_under_the_rotors_and_weak_outside():
    m = dw.DownwashModel()
    r = np.linspace(0.0, 0.5, 501)
    v = np.array([m.down_speed_mps(T_HOVER, x, 0.16) for x in r])
    peak_r = r[v.argmax()]
    assert abs(peak_r - 0.21) < 0.01  # the paper: top speed at ~21 cm
    assert v[80] < 0.2 * v.max()  # weak at 8 cm
    assert v[300] < 0.2 * v.max()  # weak again at 30 cm
    assert v[0] < 0.01 * v.max()  # the hub
    assert v[180] > 0.5 * v.max() and v[240] > 0.5 * v.max()  # strong under the rotors


def test_jet_keeps_its_momentum_flux_and_widens_with_depth():
    m = dw.DownwashModel()
    r = np.linspace(0.0, 2.0, 4001)
    for depth in (0.16, 0.5, 1.0, 2.0):
        v = np.array([m.down_speed_mps(T_HOVER, x, depth) for x in r])
        flux = np.trapezoid(dw.RHO_KG_M3 * v * v * 2 * math.pi * r, r)
        assert abs(flux / T_HOVER - 1.0) < 0.15, (depth, flux)
    assert m.ring(1.0)[1] > m.ring(0.16)[1]
    assert m.peak_speed_mps(T_HOVER, 1.0) < m.peak_speed_mps(T_HOVER, 0.16)
    assert m.down_speed_mps(T_HOVER, 0.2, -0.1) == 0.0  # nothing above the rotors


def test_outwash_near_the_ground_and_none_high_up():
    m = dw.DownwashModel()
    down, radial = m.flow_mps(T_HOVER, 0.35, 0.45, rotor_height_m=0.5)  # 5 cm above ground
    assert radial > 2.0  # enough to tip an empty bottle (vehicle.md §5: 1.9-3 m/s)
    down, radial = m.flow_mps(T_HOVER, 0.35, 0.45, rotor_height_m=3.0)  # 2.55 m above ground
    assert radial < 0.01


def test_ground_effect_gain_is_small_and_bounded():
    assert dw.ground_effect_gain(5.0) < 1.001
    assert 1.01 < dw.ground_effect_gain(0.3) < 1.03
    assert dw.ground_effect_gain(0.0) <= 1.34


def _bottle_force_with_vehicle_at(dx_ned, height_m):
    w = World({"target_pos_m": [dx_ned, 0.0]}, seed=0)
    w.data.qpos[2] = height_m
    mujoco.mj_forward(w.model, w.data)
    w.thrust_n = np.full(6, T_HOVER / 6)
    w._apply_downwash()
    f = w.data.xfrc_applied[w._bottle, :3].copy()
    w.close()
    return f


def test_world_pushes_the_bottle_only_under_the_rotor_ring():
    # bottle 21 cm ahead of the centre (under the ring), vehicle 0.5 m above it: pushed down
    f_under = _bottle_force_with_vehicle_at(0.21, 0.55)
    assert f_under[2] < -0.05
    # bottle right under the hub: weak
    f_hub = _bottle_force_with_vehicle_at(0.0, 0.55)
    assert abs(f_hub[2]) < 0.3 * abs(f_under[2])
    # bottle 2 m away (the start): nothing
    f_far = _bottle_force_with_vehicle_at(2.0, 0.55)
    assert np.linalg.norm(f_far) < 1e-3
