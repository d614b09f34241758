"""PX4's multicopter controller cascade, in Python, for the simulated hexacopter.

Why: the daemon talks to PX4, so the stand-in must fly like PX4 — same loops, same parameter names
and defaults, same setpoint semantics — or the mission code is tuned against the wrong vehicle.
Sources (vehicle.md §1): PositionControl.cpp (position P -> velocity PID with D on the measured
acceleration and anti-windup -> acceleration -> thrust vector), ControlMath (tilt limit,
bodyzToAttitude), AttitudeControl.cpp (quaternion P with yaw weight, reduced attitude),
RateControl.cpp (rate PID, integrator frozen when landed and blocked towards saturation, I factor),
ControlAllocationSequentialDesaturation.cpp (pseudo-inverse mix, airmode off: thrust may only be
reduced, roll then pitch desaturated, yaw last with 15 % headroom), and the output thrust model
THR_MDL_FAC of PX4's mixer module.

Setpoint semantics are PX4's ``trajectory_setpoint``: NaN = not controlled.
position finite -> position control (velocity/acceleration finite are feed-forward);
position NaN, velocity finite -> velocity control; both NaN, acceleration finite -> acceleration;
yaw NaN -> the current yaw is kept as setpoint each cycle (PX4: ``_yaw_sp = yaw``), so only
``yaw_rate`` (NaN = 0) acts. Axes are paired as in PX4: x/y together and z alone. An axis with
nothing finite gets a zero-velocity setpoint (PX4's failsafe setpoint would; documented choice).

On the ground (``landed``) and without a take-off request (FlightTask::_checkTakeoff: a position
setpoint > 0.2 m above, or a climb faster than 0.3 m/s) the setpoint is replaced by PX4's
"stay on the ground" one (acceleration 100 m/s² down → thrust MPC_THR_MIN, integrators reset),
as mc_pos_control does before take-off; with a take-off request it flies with the integrators
frozen until the land detector clears ``landed``.

This airframe's settings (differences from PX4's defaults, and why):
* THR_MDL_FAC = 1.0: the simulated rotors' thrust is quadratic in the command (world.py), so the
  airframe sets PX4's thrust model factor to linearise thrust, as PX4's docs advise.
* MPC_THR_HOVER = 0.50: 4.08 kg * g / (6 * 13.4 N) = 0.498 of full thrust (vehicle.md §4).
* Rate gains: PX4's defaults (0.15/0.2/0.003) are for ~1.5 kg quads. Here a normalised roll torque
  of 1 is 11 N m on a composite Ixx/Iyy of 0.063/0.079 kg m² (140–175 rad/s²), about two thirds of
  a typical 450 quad's authority, so P, I and D are scaled up by 1.5 (MC_ROLLRATE_P/MC_PITCHRATE_P
  0.225, I 0.3, D 0.0045; yaw P 0.3) to keep PX4's rate-loop bandwidth; the structure is unchanged.
  PX4's defaults also fly it (a 2 m step: same 10 % overshoot; rate-tracking error 0.14 vs
  0.12 rad/s rms with the scaled gains).

Rotor order and geometry are PX4's 6001_hexa_x (world.ROTOR_POS_FRD_M / ROTOR_SPIN).
Sans-IO: ``update(dt_s, ...)`` takes time in; nothing here reads a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

G = 9.80665
NAN = float("nan")

DEFAULT_PARAMS: dict[str, float] = {
    # position / velocity (multicopter_position_control_*_params.yaml defaults)
    "MPC_XY_P": 0.95, "MPC_Z_P": 1.0,
    "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4, "MPC_XY_VEL_D_ACC": 0.2,
    "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_I_ACC": 2.0, "MPC_Z_VEL_D_ACC": 0.0,
    "MPC_THR_HOVER": 0.50, "MPC_THR_XY_MARG": 0.3, "MPC_VELD_LP": 5.0,
    "MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_TILTMAX_AIR": 45.0, "MPC_THR_MIN": 0.12, "MPC_THR_MAX": 1.0,
    # attitude (mc_att_control_params.yaml)
    "MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0, "MC_YAW_P": 2.8, "MC_YAW_WEIGHT": 0.4,
    "MC_ROLLRATE_MAX": 220.0, "MC_PITCHRATE_MAX": 220.0, "MC_YAWRATE_MAX": 200.0,
    # rates (mc_rate_control_params.yaml; P/I/D scaled for this airframe, see the module doc)
    "MC_ROLLRATE_P": 0.225, "MC_ROLLRATE_I": 0.3, "MC_ROLLRATE_D": 0.0045,
    "MC_ROLLRATE_FF": 0.0, "MC_ROLLRATE_K": 1.0,
    "MC_PITCHRATE_P": 0.225, "MC_PITCHRATE_I": 0.3, "MC_PITCHRATE_D": 0.0045,
    "MC_PITCHRATE_FF": 0.0, "MC_PITCHRATE_K": 1.0,
    "MC_YAWRATE_P": 0.3, "MC_YAWRATE_I": 0.1, "MC_YAWRATE_D": 0.0,
    "MC_YAWRATE_FF": 0.0, "MC_YAWRATE_K": 1.0,
    "MC_RR_INT_LIM": 0.3, "MC_PR_INT_LIM": 0.3, "MC_YR_INT_LIM": 0.3,
    "IMU_DGYRO_CUTOFF": 30.0,
    # outputs
    "THR_MDL_FAC": 1.0,
}


@dataclass
class ControlState:
    """The estimate the controller flies on (NED/FRD)."""

    p_ned: np.ndarray
    v_ned: np.ndarray
    q_body_to_ned: np.ndarray  # (w, x, y, z)
    omega_frd: np.ndarray


def _nan3() -> np.ndarray:
    return np.full(3, NAN)


@dataclass
class TrajectorySetpoint:
    """PX4's trajectory_setpoint: NaN = not controlled."""

    pos_ned: np.ndarray = field(default_factory=_nan3)
    vel_ned: np.ndarray = field(default_factory=_nan3)
    acc_ned: np.ndarray = field(default_factory=_nan3)
    yaw_rad: float = NAN
    yaw_rate: float = NAN


# --- small quaternion helpers on tuples (faster than numpy for 4-vectors) -------------------

def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _qinv(q):
    return (q[0], -q[1], -q[2], -q[3])


def _qnorm(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _dcm_z(q):
    """Third column of the rotation matrix (body z in the world frame)."""
    w, x, y, z = q
    return (2.0 * (w * y + x * z), 2.0 * (y * z - w * x), w * w - x * x - y * y + z * z)


def _rotate_inv(q, v):
    """R(q)^T v."""
    return _rotate(_qinv(q), v)


def _rotate(q, v):
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 q_vec x v; v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def _quat_between(src, dst):
    """matrix::Quaternion(src, dst): the shortest rotation from src to dst (PX4's corner cases)."""
    cx = src[1] * dst[2] - src[2] * dst[1]
    cy = src[2] * dst[0] - src[0] * dst[2]
    cz = src[0] * dst[1] - src[1] * dst[0]
    dt = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cx * cx + cy * cy + cz * cz) < 1e-5 and dt < 0.0:
        a = (abs(src[0]), abs(src[1]), abs(src[2]))
        if a[0] < a[1]:
            axis = (1.0, 0.0, 0.0) if a[0] < a[2] else (0.0, 0.0, 1.0)
        else:
            axis = (0.0, 1.0, 0.0) if a[1] < a[2] else (0.0, 0.0, 1.0)
        cx = src[1] * axis[2] - src[2] * axis[1]
        cy = src[2] * axis[0] - src[0] * axis[2]
        cz = src[0] * axis[1] - src[1] * axis[0]
        w = 0.0
    else:
        n2 = (src[0] ** 2 + src[1] ** 2 + src[2] ** 2) * (dst[0] ** 2 + dst[1] ** 2 + dst[2] ** 2)
        w = dt + math.sqrt(n2)
    return _qnorm((w, cx, cy, cz))


def _dcm_to_quat(bx, by, bz):
    """Quaternion of the rotation matrix with columns bx, by, bz (matrix::Quaternion(Dcm))."""
    r00, r10, r20 = bx
    r01, r11, r21 = by
    r02, r12, r22 = bz
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        return _qnorm((0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s))
    if r00 > r11 and r00 > r22:
        s = math.sqrt(1.0 + r00 - r11 - r22) * 2.0
        return _qnorm(((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s))
    if r11 > r22:
        s = math.sqrt(1.0 + r11 - r00 - r22) * 2.0
        return _qnorm(((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s))
    s = math.sqrt(1.0 + r22 - r00 - r11) * 2.0
    return _qnorm(((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s))


def _yaw_of(q):
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


_finite = math.isfinite


def _clamp(x, lo, hi):
    return lo if x < lo else hi if x > hi else x


def hexa_x_mix(rotor_pos_frd: np.ndarray, spin: np.ndarray, km: float = 0.05) -> np.ndarray:
    """PX4's normalised pseudo-inverse mix (n x 4: roll, pitch, yaw, thrust-z) for rotors whose
    thrust is along body -z (ActuatorEffectivenessRotors + normalizeControlAllocationMatrix)."""
    n = len(rotor_pos_frd)
    B = np.zeros((4, n))
    for i, (p, s) in enumerate(zip(rotor_pos_frd, spin)):
        # thrust T along -z at p: moment = p x (0, 0, -T) = (-p_y T, p_x T, 0); yaw = KM * T
        B[0, i] = -p[1]
        B[1, i] = p[0]
        B[2, i] = km * s
        B[3, i] = -1.0
    mix = np.linalg.pinv(B)
    roll_scale = math.sqrt(float(mix[:, 0] @ mix[:, 0]) / (n / 2.0))
    pitch_scale = math.sqrt(float(mix[:, 1] @ mix[:, 1]) / (n / 2.0))
    rp = max(roll_scale, pitch_scale)
    mix[:, 0] /= rp
    mix[:, 1] /= rp
    mix[:, 2] /= float(mix[:, 2].max())
    mix[:, 3] /= float(np.abs(mix[:, 3]).sum() / n)
    return mix


class MulticopterController:
    """PX4's position -> velocity -> acceleration -> attitude -> rate -> allocation cascade."""

    def __init__(self, params: Optional[dict] = None):
        from .world import ROTOR_POS_FRD_M, ROTOR_SPIN, ROTOR_KM_M

        self._mix = hexa_x_mix(ROTOR_POS_FRD_M, ROTOR_SPIN, ROTOR_KM_M)
        self._mix_cols = [tuple(float(v) for v in self._mix[:, j]) for j in range(4)]
        self.params = dict(DEFAULT_PARAMS)
        self.set_params(params or {})
        self.reset()

    # ------------------------------------------------------------------ parameters

    def set_params(self, params: dict) -> None:
        """Apply PX4-named parameters; names this controller does not use are ignored (so a
        whole PX4 parameter table can be passed), used ones must be finite numbers."""
        for key, raw in params.items():
            if key not in DEFAULT_PARAMS:
                continue
            try:
                val = float(raw)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"controller: parameter {key} must be a number, got {raw!r}") from exc
            if not math.isfinite(val):
                raise ValueError(f"controller: parameter {key} must be finite, got {raw!r}")
            self.params[key] = val
        p = self.params
        if not 0.05 <= p["MPC_THR_HOVER"] <= 0.9:
            raise ValueError(f"controller: MPC_THR_HOVER {p['MPC_THR_HOVER']} outside [0.05, 0.9]")
        self.k_pos = (p["MPC_XY_P"], p["MPC_XY_P"], p["MPC_Z_P"])
        self.k_vel_p = (p["MPC_XY_VEL_P_ACC"], p["MPC_XY_VEL_P_ACC"], p["MPC_Z_VEL_P_ACC"])
        self.k_vel_i = (p["MPC_XY_VEL_I_ACC"], p["MPC_XY_VEL_I_ACC"], p["MPC_Z_VEL_I_ACC"])
        self.k_vel_d = (p["MPC_XY_VEL_D_ACC"], p["MPC_XY_VEL_D_ACC"], p["MPC_Z_VEL_D_ACC"])
        self.hover_thrust = p["MPC_THR_HOVER"]
        self.tilt_max = math.radians(p["MPC_TILTMAX_AIR"])
        yaw_w = _clamp(p["MC_YAW_WEIGHT"], 0.0, 1.0)
        self.yaw_w = yaw_w
        self.k_att = (p["MC_ROLL_P"], p["MC_PITCH_P"],
                      p["MC_YAW_P"] / yaw_w if yaw_w > 1e-4 else p["MC_YAW_P"])
        self.rate_max = (math.radians(p["MC_ROLLRATE_MAX"]), math.radians(p["MC_PITCHRATE_MAX"]),
                         math.radians(p["MC_YAWRATE_MAX"]))
        axes = ("ROLL", "PITCH", "YAW")
        k = [p[f"MC_{a}RATE_K"] for a in axes]
        self.k_rate_p = tuple(k[i] * p[f"MC_{a}RATE_P"] for i, a in enumerate(axes))
        self.k_rate_i = tuple(k[i] * p[f"MC_{a}RATE_I"] for i, a in enumerate(axes))
        self.k_rate_d = tuple(k[i] * p[f"MC_{a}RATE_D"] for i, a in enumerate(axes))
        self.k_rate_ff = tuple(k[i] * p[f"MC_{a}RATE_FF"] for i, a in enumerate(axes))
        self.rate_int_lim = (p["MC_RR_INT_LIM"], p["MC_PR_INT_LIM"], p["MC_YR_INT_LIM"])

    def reset(self) -> None:
        self.vel_int = [0.0, 0.0, 0.0]
        self.rate_int = [0.0, 0.0, 0.0]
        self._v_prev: Optional[tuple] = None
        self._vel_dot = [0.0, 0.0, 0.0]
        self._w_prev: Optional[tuple] = None
        self._w_dot = [0.0, 0.0, 0.0]
        self._thr_sp = (0.0, 0.0, -self.hover_thrust)
        self._sat_pos = [False, False, False]
        self._sat_neg = [False, False, False]
        # outputs of the last update, for telemetry (ATTITUDE_TARGET etc.)
        self.vel_sp_ned = (0.0, 0.0, 0.0)
        self.acc_sp_ned = (0.0, 0.0, 0.0)
        self.thrust_sp_ned = (0.0, 0.0, 0.0)
        self.att_sp_q = (1.0, 0.0, 0.0, 0.0)
        self.rate_sp_frd = (0.0, 0.0, 0.0)
        self.torque_sp = (0.0, 0.0, 0.0)
        self.collective_thrust = 0.0
        self.actuator_sp = np.zeros(6)

    # ------------------------------------------------------------------ the cascade

    def update(self, dt_s: float, est: ControlState, sp: TrajectorySetpoint, armed: bool,
               landed: bool) -> np.ndarray:
        """One cycle of every loop; returns motor commands [0, 1] in PX4's motor order."""
        if not armed:
            self.reset()
            return np.zeros(6)
        if not dt_s > 0.0:
            raise ValueError(f"controller: dt_s must be > 0, got {dt_s}")
        q = tuple(float(v) for v in est.q_body_to_ned)
        q = _qnorm(q)
        pos = tuple(float(v) for v in est.p_ned)
        vel = tuple(float(v) for v in est.v_ned)
        omega = tuple(float(v) for v in est.omega_frd)

        # filtered derivatives (D terms act on measurements, not errors)
        a_v = 1.0 - math.exp(-2.0 * math.pi * self.params["MPC_VELD_LP"] * dt_s)
        if self._v_prev is not None:
            for i in range(3):
                self._vel_dot[i] += a_v * ((vel[i] - self._v_prev[i]) / dt_s - self._vel_dot[i])
        self._v_prev = vel
        a_w = 1.0 - math.exp(-2.0 * math.pi * self.params["IMU_DGYRO_CUTOFF"] * dt_s)
        if self._w_prev is not None:
            for i in range(3):
                self._w_dot[i] += a_w * ((omega[i] - self._w_prev[i]) / dt_s - self._w_dot[i])
        self._w_prev = omega

        yaw = _yaw_of(q)
        thr_sp, yaw_sp, yawspeed_sp = self._position_velocity(dt_s, pos, vel, sp, yaw, landed)
        q_sp, thrust = self._thrust_to_attitude(thr_sp, yaw_sp)
        self.att_sp_q = q_sp
        rate_sp = self._attitude(q, q_sp, yawspeed_sp)
        self.rate_sp_frd = rate_sp
        torque = self._rates(dt_s, omega, rate_sp, landed)
        self.torque_sp = torque
        self.collective_thrust = thrust
        act = self._allocate(torque, thrust)
        self.actuator_sp = np.array(act)
        return self._output(act)

    @staticmethod
    def want_takeoff(pos, sp: TrajectorySetpoint) -> bool:
        """FlightTask::_checkTakeoff: the setpoint is > 0.2 m above us or climbs faster than 0.3 m/s."""
        pz = float(sp.pos_ned[2])
        vz = float(sp.vel_ned[2])
        return (_finite(pz) and pz < pos[2] - 0.2) or (_finite(vz) and vz < -0.3)

    def _position_velocity(self, dt, pos, vel, sp: TrajectorySetpoint, yaw, landed):
        if landed and not self.want_takeoff(pos, sp):
            # mc_pos_control before take-off (TakeoffHandling < rampup): no corrections, an
            # acceleration setpoint that keeps the vehicle on the ground (thrust at MPC_THR_MIN),
            # integrators reset
            self.vel_int = [0.0, 0.0, 0.0]
            sp = TrajectorySetpoint(acc_ned=np.array([0.0, 0.0, 100.0]))
        psp = [float(v) for v in sp.pos_ned]
        vsp = [float(v) for v in sp.vel_ned]
        asp = [float(v) for v in sp.acc_ned]
        # an axis group with nothing finite: hold zero velocity (see the module doc)
        for group in ((0, 1), (2,)):
            if not any(_finite(psp[i]) or _finite(vsp[i]) or _finite(asp[i]) for i in group):
                for i in group:
                    vsp[i] = 0.0

        # _positionControl
        vel_sp_pos = [0.0, 0.0, 0.0]
        vel_sp = list(vsp)
        for i in range(3):
            e = (psp[i] - pos[i]) * self.k_pos[i]
            if _finite(e):
                vel_sp_pos[i] = e
                vel_sp[i] = vel_sp[i] + e if _finite(vel_sp[i]) else e
        # constrainXY: the position term has priority over the feed-forward
        ff = [(vel_sp[i] - vel_sp_pos[i]) if _finite(vel_sp[i]) else 0.0 for i in range(2)]
        if _finite(vel_sp[0]) and _finite(vel_sp[1]):
            vx, vy = _constrain_xy(vel_sp_pos[0], vel_sp_pos[1], ff[0], ff[1],
                                   self.params["MPC_XY_VEL_MAX"])
            vel_sp[0], vel_sp[1] = vx, vy
        if _finite(vel_sp[2]):
            vel_sp[2] = _clamp(vel_sp[2], -self.params["MPC_Z_VEL_MAX_UP"],
                               self.params["MPC_Z_VEL_MAX_DN"])

        # _velocityControl
        acc_sp = list(asp)
        vel_err = [0.0, 0.0, 0.0]
        for i in range(3):
            if _finite(vel_sp[i]):
                vel_err[i] = vel_sp[i] - vel[i]
                a = vel_err[i] * self.k_vel_p[i] + self.vel_int[i] - self._vel_dot[i] * self.k_vel_d[i]
                acc_sp[i] = acc_sp[i] + a if _finite(acc_sp[i]) else a
            else:
                vel_err[i] = NAN
        for i in range(3):
            if not _finite(acc_sp[i]):
                acc_sp[i] = 0.0
        self.vel_sp_ned = tuple(v if _finite(v) else 0.0 for v in vel_sp)
        self.acc_sp_ned = tuple(acc_sp)

        # _accelerationControl
        bz = (-acc_sp[0], -acc_sp[1], G)
        n = math.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
        bz = (bz[0] / n, bz[1] / n, bz[2] / n)
        bz = _limit_tilt(bz, self.tilt_max)
        th = self.hover_thrust
        collective = (acc_sp[2] * (th / G) - th) / bz[2]
        collective = min(collective, -self.params["MPC_THR_MIN"])
        thr = [bz[0] * collective, bz[1] * collective, bz[2] * collective]

        # vertical anti-windup
        lim_min, lim_max = self.params["MPC_THR_MIN"], self.params["MPC_THR_MAX"]
        if _finite(vel_err[2]):
            if (thr[2] >= -lim_min and vel_err[2] >= 0.0) or (thr[2] <= -lim_max and vel_err[2] <= 0.0):
                vel_err[2] = 0.0
        # vertical priority with a horizontal margin
        xy_norm = math.hypot(thr[0], thr[1])
        allocated = min(xy_norm, self.params["MPC_THR_XY_MARG"])
        z_max2 = lim_max * lim_max - allocated * allocated
        thr[2] = max(thr[2], -math.sqrt(max(z_max2, 0.0)))
        xy_max2 = lim_max * lim_max - thr[2] * thr[2]
        xy_max = math.sqrt(xy_max2) if xy_max2 > 0.0 else 0.0
        if xy_norm > xy_max:
            thr[0] = thr[0] / xy_norm * xy_max
            thr[1] = thr[1] / xy_norm * xy_max
        # horizontal tracking anti-windup
        k_p = self.k_vel_p[0]
        if k_p > 1e-6:
            prod = (thr[0] * (G / th), thr[1] * (G / th))
            if acc_sp[0] ** 2 + acc_sp[1] ** 2 > prod[0] ** 2 + prod[1] ** 2:
                lim = prod
            else:
                lim = (acc_sp[0], acc_sp[1])
            arw = 2.0 / k_p
            for i in range(2):
                if _finite(vel_err[i]):
                    vel_err[i] -= arw * (acc_sp[i] - lim[i])
        # integrate (frozen when landed, as PX4 holds the integrators on the ground)
        if not landed:
            for i in range(3):
                if _finite(vel_err[i]):
                    self.vel_int[i] += vel_err[i] * self.k_vel_i[i] * dt
            self.vel_int[2] = _clamp(self.vel_int[2], -G, G)
        self._thr_sp = tuple(thr)
        self.thrust_sp_ned = tuple(thr)

        yaw_sp = float(sp.yaw_rad) if _finite(float(sp.yaw_rad)) else yaw
        yawspeed = float(sp.yaw_rate) if _finite(float(sp.yaw_rate)) else 0.0
        return thr, yaw_sp, yawspeed

    @staticmethod
    def _thrust_to_attitude(thr, yaw_sp):
        """ControlMath::thrustToAttitude / bodyzToAttitude."""
        bz = (-thr[0], -thr[1], -thr[2])
        n = math.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
        if n < 1e-7:
            bz = (0.0, 0.0, 1.0)
        else:
            bz = (bz[0] / n, bz[1] / n, bz[2] / n)
        yc = (-math.sin(yaw_sp), math.cos(yaw_sp), 0.0)
        bx = (yc[1] * bz[2] - yc[2] * bz[1], yc[2] * bz[0] - yc[0] * bz[2], yc[0] * bz[1] - yc[1] * bz[0])
        if bz[2] < 0.0:
            bx = (-bx[0], -bx[1], -bx[2])
        if abs(bz[2]) < 1e-6:
            bx = (0.0, 0.0, 1.0)
        nx = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
        bx = (bx[0] / nx, bx[1] / nx, bx[2] / nx)
        by = (bz[1] * bx[2] - bz[2] * bx[1], bz[2] * bx[0] - bz[0] * bx[2], bz[0] * bx[1] - bz[1] * bx[0])
        return _dcm_to_quat(bx, by, bz), n

    def _attitude(self, q, qd, yawspeed_sp):
        """AttitudeControl::update (tilt priority, yaw weight)."""
        e_z = _dcm_z(q)
        e_z_d = _dcm_z(qd)
        qd_red = _quat_between(e_z, e_z_d)
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            qd_red = qd
        else:
            qd_red = _qmul(qd_red, q)
        q_mix = _qmul(_qinv(qd_red), qd)
        if q_mix[0] < 0.0:
            q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
        w0 = _clamp(q_mix[0], -1.0, 1.0)
        w3 = _clamp(q_mix[3], -1.0, 1.0)
        qd = _qmul(qd_red, (math.cos(self.yaw_w * math.acos(w0)), 0.0, 0.0,
                            math.sin(self.yaw_w * math.asin(w3))))
        qe = _qmul(_qinv(q), qd)
        if qe[0] < 0.0:
            qe = (-qe[0], -qe[1], -qe[2], -qe[3])
        eq = (2.0 * qe[1], 2.0 * qe[2], 2.0 * qe[3])
        rate = [eq[i] * self.k_att[i] for i in range(3)]
        if _finite(yawspeed_sp):
            zb = _rotate_inv(q, (0.0, 0.0, 1.0))
            for i in range(3):
                rate[i] += zb[i] * yawspeed_sp
        return tuple(_clamp(rate[i], -self.rate_max[i], self.rate_max[i]) for i in range(3))

    def _rates(self, dt, omega, rate_sp, landed):
        """RateControl::update."""
        torque = []
        err = [rate_sp[i] - omega[i] for i in range(3)]
        for i in range(3):
            torque.append(self.k_rate_p[i] * err[i] + self.rate_int[i]
                          - self.k_rate_d[i] * self._w_dot[i] + self.k_rate_ff[i] * rate_sp[i])
        if not landed:
            for i in range(3):
                e = err[i]
                if self._sat_pos[i]:
                    e = min(e, 0.0)
                if self._sat_neg[i]:
                    e = max(e, 0.0)
                f = e / math.radians(400.0)
                i_factor = max(0.0, 1.0 - f * f)
                r = self.rate_int[i] + i_factor * self.k_rate_i[i] * e * dt
                if math.isfinite(r):
                    self.rate_int[i] = _clamp(r, -self.rate_int_lim[i], self.rate_int_lim[i])
        return tuple(_clamp(t, -1.0, 1.0) for t in torque)

    def _allocate(self, torque, thrust):
        """Sequential desaturation, MC_AIRMODE = 0."""
        roll, pitch, yaw, tz = self._mix_cols
        n = 6
        c_thr = -thrust  # thrust_sp z in FRD (negative = up); the mix's z column is negative
        act = [roll[i] * torque[0] + pitch[i] * torque[1] + tz[i] * c_thr for i in range(n)]
        lo, hi = [0.0] * n, [1.0] * n
        _desaturate(act, tz, lo, hi, increase_only=True)
        _desaturate(act, roll, lo, hi)
        _desaturate(act, pitch, lo, hi)
        # mixYaw
        for i in range(n):
            act[i] += yaw[i] * torque[2]
        hi_yaw = [h + (h - l) * 0.15 for h, l in zip(hi, lo)]
        _desaturate(act, yaw, lo, hi_yaw)
        _desaturate(act, tz, lo, hi, increase_only=True)
        # saturation flags for the rate integrators (ControlAllocator's saturation report)
        sat_hi = [a >= h - 1e-6 for a, h in zip(act, hi)]
        sat_lo = [a <= l + 1e-6 for a, l in zip(act, lo)]
        for ax, col in enumerate((roll, pitch, yaw)):
            pos = neg = False
            for i in range(n):
                if col[i] > 0.2:
                    pos |= sat_hi[i]
                    neg |= sat_lo[i]
                elif col[i] < -0.2:
                    pos |= sat_lo[i]
                    neg |= sat_hi[i]
            self._sat_pos[ax] = pos
            self._sat_neg[ax] = neg
        return [_clamp(a, 0.0, 1.0) for a in act]

    def _output(self, act) -> np.ndarray:
        """The mixer module's thrust model: thrust = (1-f) u + f u² inverted for u."""
        f = self.params["THR_MDL_FAC"]
        if f > 1e-6:
            a, b = f, 1.0 - f
            t1 = b / (2.0 * a)
            t2 = b * b / (4.0 * a * a)
            out = [-t1 + math.sqrt(max(t2 + x / a, 0.0)) for x in act]
        else:
            out = list(act)
        return np.clip(np.array(out), 0.0, 1.0)


def _constrain_xy(v0x, v0y, v1x, v1y, vmax):
    """ControlMath::constrainXY: keep v0 (position term) and add as much of v1 as fits."""
    s0 = v0x * v0x + v0y * v0y
    s = (v0x + v1x) ** 2 + (v0y + v1y) ** 2
    if s <= vmax * vmax:
        return v0x + v1x, v0y + v1y
    if s0 >= vmax * vmax:
        n0 = math.sqrt(s0)
        return v0x / n0 * vmax, v0y / n0 * vmax
    if abs(math.hypot(v1x, v1y)) < 1e-3:
        n0 = math.sqrt(s0)
        return (v0x / n0 * vmax, v0y / n0 * vmax) if n0 > 0 else (0.0, 0.0)
    if s0 < 1e-3:
        n1 = math.hypot(v1x, v1y)
        return v1x / n1 * vmax, v1y / n1 * vmax
    # solve |v0 + s*u1| = vmax for s >= 0 along u1
    n1 = math.hypot(v1x, v1y)
    ux, uy = v1x / n1, v1y / n1
    b = 2.0 * (v0x * ux + v0y * uy)
    c = s0 - vmax * vmax
    sroot = (-b + math.sqrt(max(b * b - 4.0 * c, 0.0))) / 2.0
    return v0x + sroot * ux, v0y + sroot * uy


def _limit_tilt(bz, tilt_max):
    """ControlMath::limitTilt against world z (0, 0, 1) (the desired body z points up in NED's -z
    thrust sense, here the normalised (-ax, -ay, g))."""
    dot = _clamp(bz[2], -1.0, 1.0)
    angle = math.acos(dot)
    if angle <= tilt_max:
        return bz
    # rotate from world z towards bz by tilt_max
    rx, ry = bz[0], bz[1]
    nr = math.hypot(rx, ry)
    if nr < 1e-9:
        return (0.0, 0.0, 1.0)
    s = math.sin(tilt_max)
    return (rx / nr * s, ry / nr * s, math.cos(tilt_max))


def _desaturation_gain(vec, act, lo, hi):
    k_min = 0.0
    k_max = 0.0
    for i in range(len(act)):
        d = vec[i]
        if abs(d) < 0.2:
            continue
        if act[i] < lo[i]:
            k = (lo[i] - act[i]) / d
            k_min = min(k_min, k)
            k_max = max(k_max, k)
        if act[i] > hi[i]:
            k = (hi[i] - act[i]) / d
            k_min = min(k_min, k)
            k_max = max(k_max, k)
    return k_min + k_max


def _desaturate(act, vec, lo, hi, increase_only=False):
    if min(act) >= lo[0] and max(act) <= hi[0]:
        return  # nothing saturated (lo/hi are uniform here): the gain would be 0
    gain = _desaturation_gain(vec, act, lo, hi)
    if increase_only and gain < 0.0:
        return
    for i in range(len(act)):
        act[i] += gain * vec[i]
    gain = 0.5 * _desaturation_gain(vec, act, lo, hi)
    if increase_only and gain < 0.0:
        return
    for i in range(len(act)):
        act[i] += gain * vec[i]
