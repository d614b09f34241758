"""Rotor downwash over the target and ground effect on the rotors.

Why: the paper's whole arm planning is about the rotor flow blowing a light bottle away, so the
simulator must push the bottle/cube with a flow shaped like the one they measured, and the vehicle
must feel a little more thrust close to the ground.

The model (vehicle.md §5 and the paper's anemometer profile):

* Momentum theory: hover-induced velocity ``v_h = sqrt(T / (2 rho A))`` per rotor.
* Below the hexacopter the six wakes form an annular jet (a ring). Its radial profile is a
  Gaussian ring ``v(r) = v_peak * exp(-((r - r_ring)/sigma)^2)``: weak at the hub, strongest under
  the rotors, weak again outside. At the paper's measuring depth (16 cm below the rotors) the ring
  is placed at 21 cm with sigma 6.5 cm, so the flow is ~2 % of the peak at 8 cm and ~15 % at 30 cm,
  as the paper saw ("decreasing rapidly at about 8 cm and 30 cm, top speed at about 21 cm").
* Further down the ring widens (turbulent jet spreading rate ``d sigma / d h = 0.15``) and closes in
  to a single round jet by 2.5 vehicle diameters (Bauersfeld et al. 2024, arXiv 2403.13321:
  "a single turbulent jet beyond ~2.5 drone diameters"). The peak speed follows from conserving the
  jet's momentum flux: ``rho * integral(v^2 dA) = total thrust`` at every depth (a free jet keeps
  its momentum flux), so there is no free speed constant. [assumed: the ring/spread constants]
* Near the ground the jet turns into a radial wall jet (outwash) of thickness ``delta``; its speed
  is a fraction of the jet's arriving speed and decays as ``r_ring / r`` outside the ring. This is
  what tips a bottle standing near a descending vehicle. [assumed: 0.6 fraction, thickness]
* Forces on an object are quadratic drag ``0.5 rho Cd A v^2`` with the top area for the down flow
  and the side area for the outwash.
* Ground effect (optional, on by default): Cheeseman–Bennett ``T_IGE / T_OGE = 1 / (1 - (R/4z)^2)``
  per rotor, with the ratio capped at 0.5 (gain <= 1.33) so it stays finite on the ground.

All functions are pure (numbers in, numbers out); world.py evaluates them at the object's position
expressed in the vehicle's rotor-plane frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

RHO_KG_M3 = 1.225
PROP_RADIUS_M = 0.127  # 10-inch props


def hover_induced_velocity_mps(thrust_per_rotor_n: float, prop_radius_m: float = PROP_RADIUS_M,
                               rho: float = RHO_KG_M3) -> float:
    """Momentum theory hover-induced velocity ``sqrt(T / (2 rho A))``."""
    if thrust_per_rotor_n <= 0.0:
        return 0.0
    area = math.pi * prop_radius_m * prop_radius_m
    return math.sqrt(thrust_per_rotor_n / (2.0 * rho * area))


def ground_effect_gain(rotor_height_m: float, prop_radius_m: float = PROP_RADIUS_M) -> float:
    """Cheeseman–Bennett thrust ratio in ground effect, capped (see the module doc)."""
    if rotor_height_m <= 0.0:
        ratio = 0.5
    else:
        ratio = min(prop_radius_m / (4.0 * rotor_height_m), 0.5)
    return 1.0 / (1.0 - ratio * ratio)


@dataclass(frozen=True)
class DownwashModel:
    """The annular-jet flow below the vehicle (constants: see the module doc)."""

    ring_radius_m: float = 0.21
    ring_sigma_m: float = 0.065
    ref_depth_m: float = 0.16
    spread_per_m: float = 0.15
    merge_depth_m: float = 1.4  # 2.5 x 0.55 m wheelbase
    outwash_fraction: float = 0.6
    outwash_thickness_m: float = 0.08

    def ring(self, depth_m: float) -> tuple[float, float]:
        """(ring radius, sigma) at ``depth_m`` below the rotor plane."""
        extra = max(depth_m - self.ref_depth_m, 0.0)
        close = max(0.0, 1.0 - extra / max(self.merge_depth_m - self.ref_depth_m, 1e-6))
        return self.ring_radius_m * close, self.ring_sigma_m + self.spread_per_m * extra

    def peak_speed_mps(self, total_thrust_n: float, depth_m: float) -> float:
        """Peak jet speed from momentum-flux conservation ``rho * int v^2 dA = T``."""
        if total_thrust_n <= 0.0 or depth_m <= 0.0:
            return 0.0
        r0, sigma = self.ring(depth_m)
        # exact: int_0^inf exp(-a^2 (r - r0)^2) 2 pi r dr with a = sqrt(2)/sigma
        a = math.sqrt(2.0) / sigma
        area = 2.0 * math.pi * (math.exp(-(a * r0) ** 2) / (2.0 * a * a)
                                + r0 * math.sqrt(math.pi) / (2.0 * a) * (1.0 + math.erf(a * r0)))
        return math.sqrt(total_thrust_n / (RHO_KG_M3 * area))

    def down_speed_mps(self, total_thrust_n: float, r_m: float, depth_m: float) -> float:
        """Downward flow speed at radius ``r_m`` from the vehicle axis, ``depth_m`` below the rotors."""
        if depth_m <= 0.0:
            return 0.0
        r0, sigma = self.ring(depth_m)
        x = (r_m - r0) / sigma
        return self.peak_speed_mps(total_thrust_n, depth_m) * math.exp(-x * x)

    def flow_mps(self, total_thrust_n: float, r_m: float, depth_m: float,
                 rotor_height_m: float) -> tuple[float, float]:
        """(down, radial-outward) flow speed at a point; ``rotor_height_m`` is the rotor plane's
        height above the ground (the point's height is ``rotor_height_m - depth_m``)."""
        if depth_m <= 0.0 or total_thrust_n <= 0.0:
            return 0.0, 0.0
        h_point = max(rotor_height_m - depth_m, 0.0)
        down = self.down_speed_mps(total_thrust_n, r_m, depth_m)
        # the wall jet: the flow arriving at the ground turns outward
        arrive_depth = max(rotor_height_m, 1e-3)
        r0, _ = self.ring(arrive_depth)
        v_arrive = self.peak_speed_mps(total_thrust_n, arrive_depth)
        near = math.exp(-h_point / self.outwash_thickness_m)
        if r_m <= r0 or r0 <= 1e-6:
            radial_shape = r_m / max(r0, 0.05) if r0 > 1e-6 else min(r_m / 0.05, 1.0)
            radial_shape = min(radial_shape, 1.0)
        else:
            radial_shape = r0 / r_m
        radial = self.outwash_fraction * v_arrive * near * radial_shape
        return down * (1.0 - near), radial


def drag_force_n(speed_mps: float, area_m2: float, cd: float = 1.1) -> float:
    """Quadratic drag magnitude ``0.5 rho Cd A v^2``."""
    return 0.5 * RHO_KG_M3 * cd * area_m2 * speed_mps * speed_mps
