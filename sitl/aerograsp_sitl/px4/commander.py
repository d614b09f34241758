"""PX4's commander and navigator, as far as the offboard port shows them (px4-wire.md §1).

Owns: the user's mode intention and the nav state actually flown; arming with pre-arm checks and
the force code; DO_SET_MODE read as PX4 reads it (param2 = main mode, param3 = sub mode; a mode
change is always taken while disarmed, needs `can_run` while armed); the offboard-loss failsafe
(hold for COM_FAIL_ACT_T, then COM_OBL_RC_ACT); the position-loss failsafe (descend); a land
detector; the auto-disarm timers COM_DISARM_PRFLT and COM_DISARM_LAND; and navigator-like
setpoints for AUTO.TAKEOFF / LOITER / LAND / RTL, POSCTL hold and Descend. Time is passed in.

There is no RC here. Modes that need manual control (MANUAL, STABILIZED, ALTCTL, ACRO) cannot run
armed, and COM_OBL_RC_ACT 0–2 (position/altitude/manual fallbacks, which need sticks) land instead,
as PX4's further fallback without manual control does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

MANUAL, ALTCTL, POSCTL, AUTO, ACRO, OFFBOARD, STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 2, 3, 4, 5, 6
AUTO_SUBS = {1, 2, 3, 4, 5, 6, 8, 9}
MODE_NAMES = {
    (MANUAL, 0): "MANUAL", (ALTCTL, 0): "ALTCTL", (POSCTL, 0): "POSCTL", (ACRO, 0): "ACRO",
    (OFFBOARD, 0): "OFFBOARD", (STABILIZED, 0): "STABILIZED",
    (AUTO, SUB_TAKEOFF): "AUTO.TAKEOFF", (AUTO, SUB_LOITER): "AUTO.LOITER",
    (AUTO, SUB_MISSION): "AUTO.MISSION", (AUTO, SUB_RTL): "AUTO.RTL", (AUTO, SUB_LAND): "AUTO.LAND",
}
DESCEND = ("DESCEND",)  # nav state without its own custom mode; reported as AUTO.LAND

LANDED_UNDEFINED, ON_GROUND, IN_AIR, TAKEOFF, LANDING = 0, 1, 2, 3, 4

ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
ARM_FORCE_CODE = 21196


@dataclass
class Setpoint:
    """Same fields and NaN semantics as PX4's trajectory_setpoint."""

    pos_ned: np.ndarray = field(default_factory=lambda: np.full(3, math.nan))
    vel_ned: np.ndarray = field(default_factory=lambda: np.full(3, math.nan))
    acc_ned: np.ndarray = field(default_factory=lambda: np.full(3, math.nan))
    yaw_rad: float = math.nan
    yaw_rate: float = math.nan


@dataclass
class EstimateView:
    """What commander sees of the estimator at one instant."""

    p_ned: np.ndarray
    v_ned: np.ndarray
    yaw_rad: float
    xy_valid: bool
    z_valid: bool
    attitude_valid: bool


class Commander:
    def __init__(self, params):
        self.params = params
        self.armed = False
        self.user_mode = (POSCTL, 0)
        self.nav = (POSCTL, 0)
        self.failsafe: str | None = None  # None, "hold", "action"
        self.failsafe_since_s = 0.0
        self.failsafe_mode = None
        self.landed = True
        self.landed_candidate_s: float | None = None
        self.took_off = False
        self.armed_at_s = 0.0
        self.landed_at_s: float | None = None
        self.z_ground_m = 0.0
        self.anchor_p = np.zeros(3)
        self.anchor_yaw = 0.0
        self.takeoff_target_z = 0.0
        self.takeoff_ramp_z = 0.0
        self.rtl_phase = 0
        self.home_ned: np.ndarray | None = None
        self.home_yaw = 0.0
        self.ocm_time_s: float | None = None
        self.ocm_position = False
        self.ocm_velocity = False
        self.offboard_sp: Setpoint | None = None
        self.texts: list[tuple[int, str]] = []  # (severity, text) to send
        self.last_t_s = 0.0
        self.takeoff_alt_m: float | None = None

    # ---- helpers ----------------------------------------------------------------------------
    def say(self, severity: int, text: str) -> None:
        self.texts.append((severity, text))

    def offboard_available(self, t_s: float, est: EstimateView) -> bool:
        if self.ocm_time_s is None:
            return False
        if t_s >= self.ocm_time_s + self.params.get("COM_OF_LOSS_T"):
            return False
        if self.ocm_position and not (est.xy_valid and est.z_valid):
            return False
        if self.ocm_velocity and not est.xy_valid:
            return False
        return True

    def cannot_run(self, mode, t_s: float, est: EstimateView) -> str | None:
        """Why `mode` cannot run now (PX4's mode requirements), or None."""
        if not est.attitude_valid:
            return "No valid attitude estimate"
        main = mode[0]
        if main in (MANUAL, STABILIZED, ALTCTL, ACRO):
            return "No manual control input"
        if main == OFFBOARD:
            if self.ocm_time_s is None or t_s >= self.ocm_time_s + self.params.get("COM_OF_LOSS_T"):
                return "No offboard signal"
            if not self.offboard_available(t_s, est):
                return "Navigation error: No valid position estimate"
            return None
        if mode == (AUTO, SUB_LAND):
            return None
        if mode == (AUTO, SUB_MISSION):
            return "No valid mission available"
        if not (est.xy_valid and est.z_valid):
            return "Navigation error: No valid position estimate"
        return None

    @property
    def flown_mode(self):
        return self.failsafe_mode if self.failsafe_mode is not None else self.nav

    def custom_mode(self) -> tuple[int, int]:
        mode = self.flown_mode
        if mode == DESCEND:
            return AUTO, SUB_LAND
        return mode

    def _enter(self, mode, t_s: float, est: EstimateView) -> None:
        """Anchor the navigator when a mode (or failsafe mode) starts."""
        self.anchor_p = est.p_ned.copy()
        self.anchor_yaw = est.yaw_rad
        if mode == (AUTO, SUB_TAKEOFF):
            alt = self.takeoff_alt_m if self.takeoff_alt_m else self.params.get("MIS_TAKEOFF_ALT")
            base = self.z_ground_m if self.landed else est.p_ned[2]
            self.takeoff_target_z = base - alt
            self.takeoff_ramp_z = est.p_ned[2]
        if mode == (AUTO, SUB_RTL):
            self.rtl_phase = 0

    # ---- commands ---------------------------------------------------------------------------
    def arm(self, t_s: float, est: EstimateView, force: bool) -> int:
        if self.armed:
            return ACCEPTED
        if not force:
            why = self.cannot_run(self.user_mode, t_s, est)
            if why is not None:
                self.say(2, f"Arming denied: {why}")
                return TEMPORARILY_REJECTED
        self.armed = True
        self.armed_at_s = t_s
        self.took_off = False
        self.landed = True
        self.landed_at_s = None
        self.z_ground_m = est.p_ned[2]
        self.failsafe = None
        self.failsafe_mode = None
        self.nav = self.user_mode
        if est.xy_valid:
            self.home_ned = est.p_ned.copy()
            self.home_yaw = est.yaw_rad
        self._enter(self.nav, t_s, est)
        self.say(6, "Armed by external command")
        return ACCEPTED

    def disarm(self, t_s: float, force: bool, why: str = "external command") -> int:
        if not self.armed:
            return ACCEPTED
        if not self.landed and not force:
            self.say(2, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self.armed = False
        self.failsafe = None
        self.failsafe_mode = None
        self.landed = True
        self.say(6, f"Disarmed by {why}")
        return ACCEPTED

    def set_mode(self, mode, t_s: float, est: EstimateView) -> int:
        """A user mode change (DO_SET_MODE, NAV_TAKEOFF/LAND/RTL)."""
        if mode[0] == AUTO and mode[1] not in AUTO_SUBS:
            self.say(3, "Unsupported auto mode")
            return TEMPORARILY_REJECTED
        if mode[0] == AUTO and mode[1] == 0:
            mode = (AUTO, SUB_MISSION)
        if mode not in MODE_NAMES:
            return TEMPORARILY_REJECTED
        if self.armed:
            why = self.cannot_run(mode, t_s, est)
            if why is not None:
                self.say(3, f"Switching to {MODE_NAMES[mode]} is currently not available: {why}")
                return TEMPORARILY_REJECTED
        self.user_mode = mode
        self.nav = mode
        self.failsafe = None
        self.failsafe_mode = None
        self._enter(mode, t_s, est)
        return ACCEPTED

    def do_set_mode(self, base_mode: float, param2: float, param3: float, t_s: float, est: EstimateView) -> int:
        """MAV_CMD_DO_SET_MODE: param2 is the *main mode* (uint8), param3 the sub mode."""
        base = int(base_mode) & 0xFF
        if base & 1:  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            main = int(param2) & 0xFF
            sub = int(param3) & 0xFF
            if main == 0 or main not in (MANUAL, ALTCTL, POSCTL, AUTO, ACRO, OFFBOARD, STABILIZED):
                return ACCEPTED  # PX4: nothing matched, no transition attempted, still ACCEPTED
            if main != AUTO:
                sub = 0
            return self.set_mode((main, sub), t_s, est)
        if base & 4:  # MAV_MODE_FLAG_AUTO_ENABLED
            return self.set_mode((AUTO, SUB_MISSION), t_s, est)
        if base & 64:
            return self.set_mode((POSCTL, 0), t_s, est)
        return ACCEPTED

    def on_offboard_setpoint(self, sp, t_s: float) -> None:
        self.ocm_time_s = t_s
        self.ocm_position = sp.position
        self.ocm_velocity = sp.velocity
        if self.nav == (OFFBOARD, 0):
            self.offboard_sp = sp

    # ---- periodic ---------------------------------------------------------------------------
    def update(self, t_s: float, est: EstimateView, thrust_mean: float) -> None:
        dt = max(t_s - self.last_t_s, 0.0)
        self.last_t_s = t_s
        if not self.armed:
            self.landed = True
            return
        self._land_detector(t_s, est)
        self._failsafes(t_s, est)
        self._navigator_transitions(t_s, est, dt)
        self._auto_disarm(t_s)

    def _land_detector(self, t_s: float, est: EstimateView) -> None:
        height = self.z_ground_m - est.p_ned[2]
        vz = est.v_ned[2]
        vxy = float(np.hypot(est.v_ned[0], est.v_ned[1]))
        if self.landed:
            if height > 0.3 or (vz < -0.4 and height > 0.1):
                self.landed = False
                self.took_off = True
                self.landed_candidate_s = None
                self.landed_at_s = None
            return
        z_vel_max = self.params.get("LNDMC_Z_VEL_MAX") * 0.5
        descending_mode = self.flown_mode in ((AUTO, SUB_LAND), DESCEND)
        near_ground = height < 0.2 or (descending_mode and abs(vz) < z_vel_max * 0.5 and height < 0.5)
        if near_ground and abs(vz) < z_vel_max and vxy < self.params.get("LNDMC_XY_VEL_MAX") * 0.33:
            if self.landed_candidate_s is None:
                self.landed_candidate_s = t_s
            elif t_s - self.landed_candidate_s > 1.0:
                self.landed = True
                self.landed_at_s = t_s
                self.say(6, "Landing detected")
        else:
            self.landed_candidate_s = None

    def _failsafes(self, t_s: float, est: EstimateView) -> None:
        position_ok = est.xy_valid and est.z_valid
        if self.nav == (OFFBOARD, 0):
            lost = not self.offboard_available(t_s, est)
            if lost and self.failsafe is None:
                self.failsafe = "hold"
                self.failsafe_since_s = t_s
                self.failsafe_mode = (AUTO, SUB_LOITER) if position_ok else DESCEND
                self._enter(self.failsafe_mode, t_s, est)
                self.say(4, "Failsafe activated: offboard control signal lost, holding")
            elif not lost and self.failsafe == "hold":
                self.failsafe = None
                self.failsafe_mode = None
                self.say(6, "Failsafe cleared: offboard control signal regained")
            elif self.failsafe == "hold" and not position_ok and self.failsafe_mode != DESCEND:
                self.failsafe_mode = DESCEND  # nothing to hold a position with
                self._enter(DESCEND, t_s, est)
                self.say(4, "Failsafe: no local position, descending")
            elif self.failsafe == "hold" and t_s - self.failsafe_since_s >= self.params.get("COM_FAIL_ACT_T"):
                act = int(self.params.get("COM_OBL_RC_ACT"))
                if act == 3:
                    mode = (AUTO, SUB_RTL)
                elif act == 5:
                    mode = (AUTO, SUB_LOITER)
                elif act in (6, 7):
                    self.failsafe = "action"
                    self.disarm(t_s, force=True, why="failsafe")
                    return
                else:
                    mode = (AUTO, SUB_LAND)
                if not position_ok:
                    mode = DESCEND
                self.failsafe = "action"
                self.failsafe_mode = mode
                self._enter(mode, t_s, est)
                self.say(4, f"Failsafe: offboard loss action {MODE_NAMES.get(mode, 'DESCEND')}")
        elif not position_ok and self.flown_mode not in (DESCEND,) and self.flown_mode != (AUTO, SUB_LAND):
            if self.flown_mode[0] in (POSCTL, AUTO):
                self.failsafe = "action"
                self.failsafe_mode = DESCEND
                self._enter(DESCEND, t_s, est)
                self.say(4, "Failsafe: no local position, descending")
        if self.failsafe_mode == (AUTO, SUB_LAND) and not position_ok:
            self.failsafe_mode = DESCEND

    def _navigator_transitions(self, t_s: float, est: EstimateView, dt: float) -> None:
        mode = self.flown_mode
        if mode == (AUTO, SUB_TAKEOFF):
            speed = self.params.get("MPC_TKO_SPEED")
            self.takeoff_ramp_z = max(self.takeoff_target_z, self.takeoff_ramp_z - speed * dt)
            if abs(est.p_ned[2] - self.takeoff_target_z) < 0.1 and self.failsafe_mode is None:
                self.say(6, "Takeoff finished, loitering")
                target_z = self.takeoff_target_z
                self.set_mode((AUTO, SUB_LOITER), t_s, est)
                self.anchor_p[2] = target_z  # PX4 loiters at the takeoff altitude, not where it was
        elif mode == (AUTO, SUB_RTL) and self.rtl_phase == 0:
            home = self.home_ned if self.home_ned is not None else self.anchor_p
            if float(np.hypot(*(est.p_ned[:2] - home[:2]))) < 0.3:
                self.rtl_phase = 1
                self.anchor_p = np.array([home[0], home[1], est.p_ned[2]])

    def _auto_disarm(self, t_s: float) -> None:
        prflt = self.params.get("COM_DISARM_PRFLT")
        if not self.took_off and prflt > 0 and t_s - self.armed_at_s > prflt:
            self.say(6, "Disarming: no takeoff within COM_DISARM_PRFLT")
            self.disarm(t_s, force=True, why="auto disarm (no takeoff)")
            return
        land_t = self.params.get("COM_DISARM_LAND")
        if self.took_off and self.landed and self.landed_at_s is not None and land_t > 0 \
                and t_s - self.landed_at_s > land_t:
            self.disarm(t_s, force=True, why="auto disarm (landed)")

    def landed_state(self) -> int:
        if not self.armed or self.landed:
            return ON_GROUND
        mode = self.flown_mode
        if mode == (AUTO, SUB_TAKEOFF):
            return TAKEOFF
        if mode in ((AUTO, SUB_LAND), DESCEND) or (mode == (AUTO, SUB_RTL) and self.rtl_phase == 1):
            return LANDING
        return IN_AIR

    def setpoint(self, est: EstimateView) -> Setpoint | None:
        """The trajectory setpoint for the controller; None while disarmed."""
        if not self.armed:
            return None
        mode = self.flown_mode
        land_speed = self.params.get("MPC_LAND_SPEED")
        a = self.anchor_p
        if mode == DESCEND:
            return Setpoint(vel_ned=np.array([math.nan, math.nan, land_speed]),
                            acc_ned=np.array([0.0, 0.0, math.nan]), yaw_rad=math.nan, yaw_rate=0.0)
        if mode == (OFFBOARD, 0):
            if self.offboard_sp is None:
                return Setpoint(pos_ned=a.copy(), yaw_rad=self.anchor_yaw)
            return Setpoint(self.offboard_sp.pos_ned.copy(), self.offboard_sp.vel_ned.copy(),
                            self.offboard_sp.acc_ned.copy(), self.offboard_sp.yaw_rad,
                            self.offboard_sp.yaw_rate)
        if mode == (AUTO, SUB_TAKEOFF):
            return Setpoint(pos_ned=np.array([a[0], a[1], self.takeoff_ramp_z]), yaw_rad=self.anchor_yaw)
        if mode == (AUTO, SUB_LAND) or (mode == (AUTO, SUB_RTL) and self.rtl_phase == 1):
            return Setpoint(pos_ned=np.array([a[0], a[1], math.nan]),
                            vel_ned=np.array([math.nan, math.nan, land_speed]), yaw_rad=self.anchor_yaw)
        if mode == (AUTO, SUB_RTL):
            home = self.home_ned if self.home_ned is not None else a
            return Setpoint(pos_ned=np.array([home[0], home[1], a[2]]), yaw_rad=self.anchor_yaw)
        # POSCTL without sticks, AUTO.LOITER, and the hold of a failsafe
        return Setpoint(pos_ned=a.copy(), yaw_rad=self.anchor_yaw)
