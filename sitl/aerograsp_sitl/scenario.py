"""Scenario files: TOML with the vehicle, the target pose, VIO delay and noise, faults, the mission
kind and a seed, validated up front with errors that name the file and the key.

Layout (every table optional except `mission`; unknown keys are errors):

    name = "hover"            seed = 1            description = "..."
    autopilot = "px4" (real PX4 SITL firmware, the default) | "standin" (the Python look-alike)
    [mission]  kind = "hover" | "arm-sweep" | "grasp", takeoff_alt_m, hover_s, timeout_s, start_after_s (simulated
               seconds after boot before the mission is started: the vehicle sits on the ground)
    [vehicle]  passed to World as is (the vehicle author's keys); the target's and the grasp's are
               checked here too: target_pos_m [x, y(, z)], target_yaw_deg, bottle_tilt_deg (-80..80),
               tape_peel_n (> 0, N: the pull-off that peels a tilted bottle's tape, world.py),
               drop_zone_ned_m [x, y] and drop_zone_radius_m (> 0, default 0.3): where the grasp
               mission is to leave the bottle at rest (required for kind "grasp"; the judge's
               dropped_in_zone); the open-topped bin on the drop zone (world.py): drop_bin (bool,
               default true with a drop zone; true needs one), drop_bin_inner_m (inner side,
               0.07 .. sqrt(2) * drop_zone_radius_m, default the largest, so the whole inside,
               corners included, lies in the zone: a bottle at rest in the bin is judged in the
               zone), drop_bin_wall_m (wall height, 0.02..0.5, default 0.12); the scene's look for
               a randomized batch: light_scale (0.3..2.0, default 1: every light's diffuse,
               specular and ambient), floor_rgb [r, g, b] (each 0..1; absent: the floor as
               modelled; given: the colour of its checker's light squares, [0.42, 0.40, 0.36] as
               modelled)
    [controller]  PX4 controller parameters by name (MPC_XY_P = ...)
    [params]   PX4 parameters at boot on top of the airframe (sitl/px4/airframes/; real PX4 gets them
               as PX4_PARAM_<NAME> and any PX4 name is taken; the stand-in knows its own list)
    [target]   p_ned_m = [x, y, z], yaw_deg
    [vio]      rate_hz, latency_ms, jitter_ms, noise_m, drift_mps, reset_prob, outlier_prob,
               frame_origin_ned_m = [x, y, z], frame_yaw_deg (the VIO frame against the world)
    [camera]   rate_hz
    [faults]   vio_dropouts = [[start_s, duration_s], ...] (simulation time, at the VIO's source);
               timed from the hover phase's start, [[after_hover_s, duration_s], ...]: fc_link_cuts
               (PX4 <-> daemon), vio_cuts and vio_freezes (the last VIO datagram repeated), both
               between the VIO and the daemon, mavlink_garbage (random bytes to the daemon's link
               port), foreign_frames (a sysid-42 GCS talking to it), camera_freezes (the last camera
               frame sent again in place of each new one); vio_jumps and vio_resets
               [[after_hover_s, jump_m], ...] (the VIO's position moved jump_m along its frame's
               x for good, unflagged or with reset_counter + 1); camera_ghosts
               [[after_hover_s, duration_s, shift_px], ...] (each frame's near objects, the
               bottle among them, a second time shift_px aside: a phantom bottle) and
               camera_rolls [[after_hover_s, duration_s, roll_deg], ...] (each frame turned
               about its principal point: every box's angle off by roll_deg); kill_daemon_after_hover_s
               (SIGKILL), term_daemon_after_hover_s (SIGTERM); px4_restarts [[at_s, down_s], ...]
               (simulation time: PX4's power cut, SIGKILL, and PX4 started again down_s later; real
               PX4 only)
    [arm]      enabled, echo, reply_latency_ms, slider_max_speed_mps, servo_max_speed_dps,
               gy53_garbage_prob, gy53_mode, silent_servos (the servo bus and GY-53 emulators on
               ptys, arm_devices.py)
    [daemon.SECTION]  overrides of the daemon's config.toml for this run (the daemon checks them)
    [judge]    max_hover_std_cm, max_tilt_deg, min_realtime_factor, max_alt_err_cm,
               max_pos_err_cm, max_ekf_err_cm
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from .arm_devices import ARM_SCHEMA, check_config as check_arm_config
from .px4.params import DEFINITIONS

MISSION_KINDS = ("hover", "arm-sweep", "grasp")
AUTOPILOTS = ("px4", "standin")
PX4_PARAM_NAME = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")
PARAM_NAMES = {d.name for d in DEFINITIONS}

# table → key → (type, default); None default = optional without value
_SCHEMA = {
    "mission": {"kind": (str, None), "takeoff_alt_m": (float, 1.5), "hover_s": (float, 20.0),
                "start_after_s": (float, 0.0),
                "timeout_s": (float, 120.0)},
    "target": {"p_ned_m": (list, [2.0, 0.0, 0.0]), "yaw_deg": (float, 0.0)},
    "vio": {"rate_hz": (float, 10.0), "latency_ms": (float, 140.0), "noise_m": (float, 0.01),
            "drift_mps": (float, 0.002), "reset_prob": (float, 0.0), "jitter_ms": (float, 0.0),
            "outlier_prob": (float, 0.0), "frame_origin_ned_m": (list, [0.0, 0.0, 0.0]),
            "frame_yaw_deg": (float, 0.0)},
    "camera": {"rate_hz": (float, 15.0)},
    "faults": {"vio_dropouts": (list, []), "kill_daemon_after_hover_s": (float, None),
               "term_daemon_after_hover_s": (float, None),
               "fc_link_cuts": (list, []), "vio_cuts": (list, []), "vio_freezes": (list, []),
               "vio_jumps": (list, []), "vio_resets": (list, []), "camera_freezes": (list, []),
               "camera_ghosts": (list, []), "camera_rolls": (list, []),
               "mavlink_garbage": (list, []), "foreign_frames": (list, []),
               "px4_restarts": (list, [])},
    "arm": dict(ARM_SCHEMA),
    "judge": {"max_hover_std_cm": (float, 5.0), "max_tilt_deg": (float, 35.0),
              "min_realtime_factor": (float, 1.0), "max_alt_err_cm": (float, 5.0),
              "max_pos_err_cm": (float, 10.0), "max_ekf_err_cm": (float, 5.0)},
}
_TOP = {"name": str, "seed": int, "description": str, "autopilot": str}
_FREE_TABLES = ("vehicle", "controller", "params", "daemon")

# PX4 parameters the stand-in boots with unless the scenario says otherwise: the aerial
# manipulator's airframe file (VIO + range finder height, offboard loss → land).
AIRFRAME_PARAMS = {
    "EKF2_EV_CTRL": 15, "EKF2_HGT_REF": 3, "EKF2_EV_DELAY": 140.0, "COM_OBL_RC_ACT": 4,
    "COM_RC_IN_MODE": 4, "MAV_TYPE": 13,
}


class ScenarioError(ValueError):
    pass


@dataclass
class Scenario:
    path: str
    name: str
    seed: int
    description: str
    mission: dict
    autopilot: str = "px4"
    vehicle: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    target: dict = field(default_factory=dict)
    vio: dict = field(default_factory=dict)
    camera: dict = field(default_factory=dict)
    faults: dict = field(default_factory=dict)
    judge: dict = field(default_factory=dict)
    arm: dict = field(default_factory=lambda: check_arm_config({}))
    daemon: dict = field(default_factory=dict)

    @property
    def drop_zone(self) -> tuple[list[float], float] | None:
        """([x, y] world NED, radius m) of the grasp mission's drop zone, or None."""
        c = self.vehicle.get("drop_zone_ned_m")
        if c is None:
            return None
        return [float(x) for x in c], float(self.vehicle.get("drop_zone_radius_m", 0.3))

    @property
    def camera_rate_hz(self) -> float:
        return self.camera["rate_hz"]

    def vio_blocked(self, t_s: float) -> bool:
        return any(start <= t_s < start + dur for start, dur in self.faults["vio_dropouts"])


def _check(where: str, key: str, value, typ):
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{where}: key '{key}' must be a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ScenarioError(f"{where}: key '{key}' must be finite, got {value!r}")
        return float(value)
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: key '{key}' must be an integer, got {value!r}")
        return value
    if not isinstance(value, typ):
        raise ScenarioError(f"{where}: key '{key}' must be a {typ.__name__}, got {value!r}")
    return value


def _numbers(where: str, key: str, value, n_min: int, n_max: int) -> list[float]:
    if (not isinstance(value, list) or not n_min <= len(value) <= n_max
            or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in value)):
        want = f"{n_min}" if n_min == n_max else f"{n_min} or {n_max}"
        raise ScenarioError(f"{where}: key '{key}' must be {want} numbers, got {value!r}")
    return [float(x) for x in value]


def _check_vehicle_target(where: str, vehicle: dict, kind: str) -> None:
    """The target's, the grasp's and the scene's [vehicle] keys, checked before anything starts
    (World checks them again, with the rest of its keys)."""
    if "target_pos_m" in vehicle:
        _numbers(where, "vehicle.target_pos_m", vehicle["target_pos_m"], 2, 3)
    if "drop_zone_ned_m" in vehicle:
        _numbers(where, "vehicle.drop_zone_ned_m", vehicle["drop_zone_ned_m"], 2, 2)
    elif kind == "grasp":
        raise ScenarioError(f"{where}: missing key 'vehicle.drop_zone_ned_m' ([x, y] NED, m: where the grasp "
                            f"mission is to leave the bottle; the judge's dropped_in_zone)")
    for key, lo, hi, open_lo in (("target_yaw_deg", -360.0, 360.0, False), ("bottle_tilt_deg", -80.0, 80.0, False),
                                 ("tape_peel_n", 0.0, 1000.0, True), ("drop_zone_radius_m", 0.0, 100.0, True)):
        if key in vehicle:
            v = _check(where, f"vehicle.{key}", vehicle[key], float)
            if not (lo < v <= hi if open_lo else lo <= v <= hi):
                raise ScenarioError(f"{where}: key 'vehicle.{key}' must be in {'(' if open_lo else '['}{lo}, {hi}], "
                                    f"got {vehicle[key]!r}")
    if "drop_bin" in vehicle:
        if not isinstance(vehicle["drop_bin"], bool):
            raise ScenarioError(f"{where}: key 'vehicle.drop_bin' must be true or false, got {vehicle['drop_bin']!r}")
        if vehicle["drop_bin"] and "drop_zone_ned_m" not in vehicle:
            raise ScenarioError(f"{where}: key 'vehicle.drop_bin' = true needs 'vehicle.drop_zone_ned_m' (the bin "
                                f"sits on the drop zone)")
    # the bin's inside within the zone, corners included (world.py)
    inner_max_m = math.sqrt(2.0) * float(vehicle.get("drop_zone_radius_m", 0.3))
    for key, lo, hi in (("drop_bin_inner_m", 0.07, inner_max_m), ("drop_bin_wall_m", 0.02, 0.5),
                        ("light_scale", 0.3, 2.0)):
        if key in vehicle:
            v = _check(where, f"vehicle.{key}", vehicle[key], float)
            if not lo <= v <= hi:
                why = (" (sqrt(2) x drop_zone_radius_m: the bin's corners inside the zone)"
                       if key == "drop_bin_inner_m" else "")
                raise ScenarioError(f"{where}: key 'vehicle.{key}' must be in [{lo}, {hi:.4g}]{why}, "
                                    f"got {vehicle[key]!r}")
    if "floor_rgb" in vehicle:
        rgb = _numbers(where, "vehicle.floor_rgb", vehicle["floor_rgb"], 3, 3)
        if not all(0.0 <= c <= 1.0 for c in rgb):
            raise ScenarioError(f"{where}: key 'vehicle.floor_rgb' needs 3 numbers in [0, 1], "
                                f"got {vehicle['floor_rgb']!r}")


def parse_scenario(data: dict, path: str = "<scenario>") -> Scenario:
    known = set(_TOP) | set(_SCHEMA) | set(_FREE_TABLES)
    for key in data:
        if key not in known:
            raise ScenarioError(f"{path}: unknown key '{key}' (known: {', '.join(sorted(known))})")
    top = {}
    for key, typ in _TOP.items():
        if key in data:
            top[key] = _check(path, key, data[key], typ)
    if "mission" not in data:
        raise ScenarioError(f"{path}: missing table [mission]")
    tables = {}
    for table, schema in _SCHEMA.items():
        raw = data.get(table, {})
        if not isinstance(raw, dict):
            raise ScenarioError(f"{path}: '{table}' must be a table")
        out = {}
        for key in raw:
            if key not in schema:
                raise ScenarioError(f"{path}: unknown key '{table}.{key}' (known: {', '.join(schema)})")
        for key, (typ, default) in schema.items():
            if key in raw:
                out[key] = _check(path, f"{table}.{key}", raw[key], typ)
            else:
                out[key] = default
        tables[table] = out
    m = tables["mission"]
    if m["kind"] is None:
        raise ScenarioError(f"{path}: missing key 'mission.kind' (one of {', '.join(MISSION_KINDS)})")
    if m["kind"] not in MISSION_KINDS:
        raise ScenarioError(f"{path}: key 'mission.kind' must be one of {', '.join(MISSION_KINDS)}, got {m['kind']!r}")
    for key in ("takeoff_alt_m", "hover_s", "timeout_s"):
        if m[key] <= 0:
            raise ScenarioError(f"{path}: key 'mission.{key}' must be > 0, got {m[key]}")
    if not 0 <= m["start_after_s"] <= 600:
        raise ScenarioError(f"{path}: key 'mission.start_after_s' must be in [0, 600], got {m['start_after_s']}")
    tgt = tables["target"]["p_ned_m"]
    if len(tgt) != 3 or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in tgt):
        raise ScenarioError(f"{path}: key 'target.p_ned_m' must be 3 numbers, got {tgt!r}")
    tables["target"]["p_ned_m"] = [float(x) for x in tgt]
    v = tables["vio"]
    if v["rate_hz"] <= 0:
        raise ScenarioError(f"{path}: key 'vio.rate_hz' must be > 0, got {v['rate_hz']}")
    if v["latency_ms"] < 0 or v["noise_m"] < 0 or v["drift_mps"] < 0:
        raise ScenarioError(f"{path}: keys 'vio.latency_ms', 'vio.noise_m', 'vio.drift_mps' must be >= 0")
    for key in ("reset_prob", "outlier_prob"):
        if not 0 <= v[key] <= 1:
            raise ScenarioError(f"{path}: key 'vio.{key}' must be in [0, 1], got {v[key]}")
    if v["jitter_ms"] < 0:
        raise ScenarioError(f"{path}: key 'vio.jitter_ms' must be >= 0, got {v['jitter_ms']}")
    org = v["frame_origin_ned_m"]
    if len(org) != 3 or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in org):
        raise ScenarioError(f"{path}: key 'vio.frame_origin_ned_m' must be 3 numbers, got {org!r}")
    v["frame_origin_ned_m"] = [float(x) for x in org]
    autopilot = top.get("autopilot", "px4")
    if autopilot not in AUTOPILOTS:
        raise ScenarioError(f"{path}: key 'autopilot' must be one of {', '.join(AUTOPILOTS)}, got {autopilot!r}")
    drops = []
    for i, d in enumerate(tables["faults"]["vio_dropouts"]):
        if (not isinstance(d, list) or len(d) != 2
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in d) or d[1] < 0):
            raise ScenarioError(f"{path}: key 'faults.vio_dropouts[{i}]' must be [start_s, duration_s >= 0], got {d!r}")
        drops.append((float(d[0]), float(d[1])))
    tables["faults"]["vio_dropouts"] = drops
    restarts = []
    for i, d in enumerate(tables["faults"]["px4_restarts"]):
        if (not isinstance(d, list) or len(d) != 2
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in d) or d[0] < 0
                or not 0 < d[1] <= 60):
            raise ScenarioError(f"{path}: key 'faults.px4_restarts[{i}]' must be [at_s >= 0, 0 < down_s <= 60], "
                                f"got {d!r}")
        restarts.append((float(d[0]), float(d[1])))
    if restarts and autopilot != "px4":
        raise ScenarioError(f"{path}: key 'faults.px4_restarts' needs autopilot = \"px4\" (the stand-in "
                            f"cannot be restarted), got {autopilot!r}")
    tables["faults"]["px4_restarts"] = restarts
    for key in ("fc_link_cuts", "vio_cuts", "vio_freezes", "mavlink_garbage", "foreign_frames", "camera_freezes"):
        windows = []
        for i, d in enumerate(tables["faults"][key]):
            if (not isinstance(d, list) or len(d) != 2
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in d)
                    or d[0] < 0 or d[1] <= 0):
                raise ScenarioError(f"{path}: key 'faults.{key}[{i}]' must be [after_hover_s >= 0, "
                                    f"duration_s > 0], got {d!r}")
            windows.append((float(d[0]), float(d[1])))
        tables["faults"][key] = windows
    for key in ("vio_jumps", "vio_resets"):
        jumps = []
        for i, d in enumerate(tables["faults"][key]):
            if (not isinstance(d, list) or len(d) != 2
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in d)
                    or d[0] < 0 or not (0 < abs(d[1]) <= 10)):
                raise ScenarioError(f"{path}: key 'faults.{key}[{i}]' must be [after_hover_s >= 0, "
                                    f"jump_m with 0 < |jump_m| <= 10], got {d!r}")
            jumps.append((float(d[0]), float(d[1])))
        tables["faults"][key] = jumps
    for key, what, lo, hi in (("camera_ghosts", "shift_px", 1, 4096), ("camera_rolls", "roll_deg", 0.1, 180)):
        edits = []
        for i, d in enumerate(tables["faults"][key]):
            if (not isinstance(d, list) or len(d) != 3
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in d)
                    or d[0] < 0 or d[1] <= 0 or not (lo <= abs(d[2]) <= hi)):
                raise ScenarioError(f"{path}: key 'faults.{key}[{i}]' must be [after_hover_s >= 0, "
                                    f"duration_s > 0, {what} with {lo} <= |{what}| <= {hi}], got {d!r}")
            edits.append((float(d[0]), float(d[1]), float(d[2])))
        tables["faults"][key] = edits
    try:
        tables["arm"] = check_arm_config(tables["arm"])
    except ValueError as e:
        raise ScenarioError(f"{path}: {e}") from None
    free = {}
    for table in _FREE_TABLES:
        raw = data.get(table, {})
        if not isinstance(raw, dict):
            raise ScenarioError(f"{path}: '{table}' must be a table")
        free[table] = dict(raw)
    # only the scenario's overrides: real PX4 boots sitl/px4/airframes/, the stand-in AIRFRAME_PARAMS
    # (sim.Sim merges them), whichever flies this run (run-sim --autopilot may override the file)
    params = {}
    for key, value in free["params"].items():
        if autopilot == "standin" and key not in PARAM_NAMES:
            raise ScenarioError(f"{path}: unknown PX4 parameter 'params.{key}' (the stand-in knows "
                                f"{len(PARAM_NAMES)}; see aerograsp_sitl/px4/params.py)")
        if autopilot == "px4" and not PX4_PARAM_NAME.match(key):
            raise ScenarioError(f"{path}: 'params.{key}' is not a PX4 parameter name (A-Z, 0-9, _, at most 16)")
        num = _check(path, f"params.{key}", value, float)
        # an integer stays an integer: PX4 types its INT32 parameters
        params[key] = value if isinstance(value, int) else num
    _check_vehicle_target(path, free["vehicle"], m["kind"])
    for key, value in free["controller"].items():
        _check(path, f"controller.{key}", value, float)
    for key, value in free["daemon"].items():
        if not isinstance(value, dict):
            raise ScenarioError(f"{path}: 'daemon.{key}' must be a table of the daemon's config section [{key}]")
    return Scenario(path=path, name=top.get("name", Path(path).stem), seed=top.get("seed", 0),
                    description=top.get("description", ""), mission=m, autopilot=autopilot, vehicle=free["vehicle"],
                    controller=free["controller"], params=params, target=tables["target"], vio=v,
                    camera=tables["camera"], faults=tables["faults"], judge=tables["judge"],
                    arm=tables["arm"], daemon=free["daemon"])


def load_scenario(path) -> Scenario:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ScenarioError(f"{path}: cannot read: {e.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{path}: not valid TOML: {e}") from None
    return parse_scenario(data, str(path))


def default_scenario() -> Scenario:
    return parse_scenario({"name": "hover", "seed": 1, "mission": {"kind": "hover"}}, "<built-in hover>")
