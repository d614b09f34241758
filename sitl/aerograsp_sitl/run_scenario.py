"""`sitl/run-scenario SCENARIO.toml [--json] [--autopilot ADDR]`: fly one scenario and judge it.

Starts the simulator (unless --autopilot names a real PX4 SITL) and the release daemon on free
ports with a temporary config, triggers the mission with `aerograsp mission start --watch`, applies
the scenario's faults, judges the flight by the simulator's ground truth, and prints one JSON
object. Its keys are a contract, documented in sitl/README.md:

    outcome "success" | "failed", reason, judged, scenario, phases {name: sim time s},
    hover_std_cm {x, y, z}, max_tilt_deg, crashed, ev_delay_est_ms, realtime_factor,
    mission_rc, failsafe {...} (fault scenarios), log_dir; for [mission] kind = "grasp" also
    grasped, dropped_in_zone, theta_err_deg, target_pos_err_cm, mission_time_s (grasp_figures)

Exit status: 0 success, 1 failed, 2 the run could not be set up (bad scenario, no daemon binary).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from . import faults, harness
from .px4.link import parse_udp_address
from .scenario import ScenarioError, load_scenario

GRIP_CLOSED_BELOW = 0.5  # the gripper's commanded opening (0 closed .. 1 open) under this is a close
# While the fingers squeeze, the bottle moves this little on its support (m).
SQUEEZE_TOL_M = 0.02
HELD_GAP_S = 0.1  # a held bottle may lose a finger's contact this long (a contact flicker) and still be held
HELD_MIN_S = 0.5  # held at least this long (from leaving its support to the release) to count as grasped
REST_WINDOW_S = 0.5  # the bottle is at rest at the end: moved under REST_TOL_M over this window
REST_TOL_M = 0.01
GRASP_KEYS = ("grasped", "dropped_in_zone", "theta_err_deg", "target_pos_err_cm", "target_abs_err_cm",
              "mission_time_s")
HOVER_SETTLE_S = 1.0  # the first second of the hover phase is the settling of the takeoff
END_WAIT_S = 30.0  # after the mission (or the daemon's death): time to land and disarm


def find_key(obj, key):
    """The first value of `key` anywhere in a JSON tree (the daemon's status layout may grow)."""
    if isinstance(obj, dict):
        if key in obj:
            return obj[key]
        for v in obj.values():
            r = find_key(v, key)
            if r is not None:
                return r
    elif isinstance(obj, list):
        for v in obj:
            r = find_key(v, key)
            if r is not None:
                return r
    return None


def wall_to_sim(truth: list[dict], wall: float) -> float | None:
    if not truth:
        return None
    walls = np.array([r["wall"] for r in truth])
    i = int(np.clip(np.searchsorted(walls, wall), 0, len(truth) - 1))
    return round(truth[i]["t"] + (wall - truth[i]["wall"]), 3)


def last_mission_end(events) -> dict | None:
    """{outcome, reason} of the last `mission_end` event, or None."""
    ends = [e for e in events if e.get("event") == "mission_end"]
    return {"outcome": ends[-1].get("outcome"), "reason": ends[-1].get("reason", "")} if ends else None


def mission_problems(mission_rc, end: dict | None) -> list[str]:
    """What is wrong with a mission that should have succeeded: its CLI's exit status and its end."""
    problems = []
    if mission_rc != 0:
        problems.append(f"mission exited with {mission_rc}")
    if end is None:
        problems.append("no mission_end event")
    elif end["outcome"] != "success":
        problems.append(f"mission ended {end['outcome']}: {end['reason']}")
    return problems


def judge(scenario, truth, events, mission_rc, stats, killed_at_wall, ev_delay_ms, gcs: dict | None = None,
          termed_at_wall: float | None = None) -> dict:
    """Judge a flight by ground truth. ``gcs`` (real PX4 only): {"heartbeats": [...], "local_positions":
    [...]} from harness.GcsMonitor, for PX4's modes and EKF2's estimate against the truth.
    ``killed_at_wall``: the daemon was SIGKILLed then (PX4 must land by itself); ``termed_at_wall``:
    it was asked to stop (SIGTERM) then, and must abort the mission and land before it exits."""
    j = scenario.judge
    out = {"outcome": "failed", "reason": "", "judged": True, "scenario": scenario.name,
           "autopilot": "px4" if gcs is not None else "standin", "phases": {},
           "hover_std_cm": None, "max_tilt_deg": None, "crashed": None, "ev_delay_est_ms": ev_delay_ms,
           "realtime_factor": stats.get("realtime_factor") if stats else None,
           # wall time the simulator gave up behind real time instead of sprinting (hil_sim)
           "lost_time_s": stats.get("lost_time_s") if stats else None, "mission_rc": mission_rc,
           "hover_alt_err_cm": None, "hover_pos_err_cm": None, "hover_s": None, "hover_wall_s": None, "ekf_err_cm": None,
           "ekf_vs_vio_cm": None, "control_err_std_cm": None,
           "ulog": stats.get("ulog") if stats else None}
    if scenario.mission["kind"] == "grasp":
        out.update(dict.fromkeys(GRASP_KEYS))
    phase_walls = {}
    for ev in events:
        if ev.get("event") == "phase" and ev.get("phase") not in out["phases"]:
            out["phases"][ev["phase"]] = wall_to_sim(truth, ev["_wall"])
            phase_walls[ev["phase"]] = ev["_wall"]
    if not truth:
        out["reason"] = "no ground truth recorded (simulator died?)"
        return out
    out["crashed"] = any(r["crashed"] for r in truth)
    out["max_tilt_deg"] = round(max(r["tilt_deg"] for r in truth), 2)
    ph = out["phases"]
    sweep = scenario.mission["kind"] == "arm-sweep"
    if sweep:
        arm_events = {e.get("what"): wall_to_sim(truth, e["_wall"]) for e in events if e.get("event") == "arm"}
        out["sweep"] = {"start_s": arm_events.get("sweep_start"), "end_s": arm_events.get("sweep_end"),
                        "failed": next((e.get("detail") for e in events
                                        if e.get("event") == "arm" and e.get("what") == "sweep_failed"), None)}
    if "hover" in ph and ph["hover"] is not None:
        t0 = ph["hover"] + HOVER_SETTLE_S
        ends = [t for name, t in ph.items() if name in ("land", "landed") and t is not None and t > t0]
        t1 = min(ends) if ends else None
        if sweep and out["sweep"]["start_s"] is not None:
            # the arm test is judged over the sweep itself: from its first move to its end
            t0 = out["sweep"]["start_s"]
            t1 = out["sweep"]["end_s"] or t1
        for fault_wall in (killed_at_wall, termed_at_wall):
            if fault_wall is not None:
                t1 = min(t1 or math.inf, wall_to_sim(truth, fault_wall))
        if t1 is None:
            t1 = truth[-1]["t"]
        win = np.array([r["p"] for r in truth if t0 <= r["t"] <= t1])
        if sweep:
            arm_rows = [r for r in truth if t0 <= r["t"] <= t1 and "slider_m" in r]
            if arm_rows:
                sl = [r["slider_m"] for r in arm_rows]
                cog = np.array([r["cog_x_cm"] for r in arm_rows])
                out["sweep"].update({
                    "s": round(t1 - t0, 2),
                    "slider_range_m": [round(min(sl), 4), round(max(sl), 4)],
                    "cog_x_cm": {"max_abs": round(float(np.abs(cog).max()), 2),
                                 "rms": round(float(np.sqrt((cog ** 2).mean())), 2)},
                    "shoulder_range_deg": [round(math.degrees(min(r["arm"][0] for r in arm_rows)), 1),
                                           round(math.degrees(max(r["arm"][0] for r in arm_rows)), 1)],
                    "wrist_max_deg": round(math.degrees(max(abs(r["arm"][2]) for r in arm_rows)), 1),
                })
        if len(win) > 10:
            sd = win.std(axis=0) * 100
            out["hover_std_cm"] = {"x": round(float(sd[0]), 2), "y": round(float(sd[1]), 2),
                                   "z": round(float(sd[2]), 2)}
            # correctness, not only spread: the hover is where it was asked, as high as asked
            start = np.array(truth[0]["p"])
            mean = win.mean(axis=0)
            out["hover_alt_err_cm"] = round(float((-(mean[2] - start[2]) - scenario.mission["takeoff_alt_m"]) * 100), 2)
            out["hover_pos_err_cm"] = round(float(np.linalg.norm(mean[:2] - start[:2]) * 100), 2)
        land_t = ph.get("land")
        if land_t is not None and land_t > ph["hover"]:
            out["hover_s"] = round(land_t - ph["hover"], 2)
            # the daemon times its hover on its own (wall) clock: below real time the simulated
            # hover is shorter by the real-time factor (CI, stop 29: 4.25 of 5 s at 0.92x)
            out["hover_wall_s"] = round(phase_walls["land"] - phase_walls["hover"], 2)
        if gcs is not None:
            # the paper's figure: the control error against the onboard estimate (it had no motion
            # capture), i.e. the spread of EKF2's position about the fixed hover setpoint; the
            # truth's spread (hover_std_cm) also has the estimator's own error in it
            est = np.array([r["p"] for r in gcs.get("local_positions", []) if t0 <= r["t"] <= t1])
            if len(est) > 10:
                est[:, :2] = est[:, :2] @ vio_to_world_xy(truth).T  # PX4's frame is the VIO's
                sd = est.std(axis=0) * 100
                out["control_err_std_cm"] = {"x": round(float(sd[0]), 2), "y": round(float(sd[1]), 2),
                                             "z": round(float(sd[2]), 2)}
        if gcs is not None and "p_vio_ned" in truth[0]:
            out["ekf_err_cm"] = ekf_error_cm(truth, gcs.get("local_positions", []), t0, t1)
            out["ekf_vs_vio_cm"] = ekf_error_cm(truth, gcs.get("local_positions", []), t0, t1, "p_vio_drifted_ned")
    grasp = scenario.mission["kind"] == "grasp"
    if grasp:
        zone = scenario.drop_zone
        out.update(grasp_figures(truth, events, zone[0] if zone else None, zone[1] if zone else 0.3))
    last = truth[-1]
    landed_disarmed = last["on_ground"] and not last["armed"]
    out["landed_disarmed"] = bool(landed_disarmed)
    out["mission_end"] = last_mission_end(events)
    rtf = out["realtime_factor"]
    if rtf is None or round(rtf, 2) < j["min_realtime_factor"]:
        out["judged"] = False
        out["reason"] = (f"realtime factor {rtf} below {j['min_realtime_factor']}: the simulator could not "
                         f"keep wall-clock time, run not judged")
        return out
    problems = []
    if out["crashed"]:
        problems.append("crashed")
    if out["max_tilt_deg"] > j["max_tilt_deg"]:
        problems.append(f"max tilt {out['max_tilt_deg']}° over {j['max_tilt_deg']}°")
    if not landed_disarmed:
        problems.append("did not end landed and disarmed")
    if stats and stats.get("end_reason"):
        problems.append(f"simulator: {stats['end_reason']}")
    if killed_at_wall is not None:
        t_kill = wall_to_sim(truth, killed_at_wall)
        if gcs is not None:
            fs = px4_failsafe_summary(truth, t_kill, gcs.get("heartbeats", []))
        else:
            fs = failsafe_summary(truth, t_kill)
        out["failsafe"] = fs
        if gcs is None and not fs["held"]:
            problems.append("no hold after the daemon died")
        if not fs["landed_by_autopilot"]:
            problems.append("the autopilot did not land after the daemon died")
        if fs["max_descent_mps"] > j.get("max_failsafe_descent_mps", 1.5):
            problems.append(f"descended at {fs['max_descent_mps']} m/s after the daemon died")
    elif termed_at_wall is not None:
        # a stop request in flight: the daemon aborts the mission and lands before it exits
        end = out["mission_end"]
        if end is None:
            problems.append("no mission_end event after the stop request")
        elif end["outcome"] != "aborted":
            problems.append(f"mission ended {end['outcome']} after the stop request, not aborted: {end['reason']}")
    else:
        problems += mission_problems(mission_rc, out["mission_end"])
        if sweep:
            sw = out["sweep"]
            if sw["start_s"] is None:
                problems.append("the arm sweep never started (no sweep_start event)")
            elif sw["end_s"] is None:
                problems.append(f"the arm sweep did not complete: {sw['failed'] or 'no sweep_end event'}")
        if grasp:
            if not out["grasped"]:
                problems.append("the bottle was not grasped (held from its support until the release)")
            if out["dropped_in_zone"] is False:
                problems.append("the bottle is not at rest in the drop zone")
        if scenario.mission["kind"] in ("hover", "arm-sweep"):
            sd = out["hover_std_cm"]
            if sd is None:
                problems.append("no hover window (no 'hover' phase event)")
            else:
                lim = j["max_hover_std_cm"]
                bad = [f"{k} {v} cm" for k, v in sd.items() if v > lim]
                if bad:
                    problems.append(f"hover σ over {lim} cm: {', '.join(bad)}")
                if abs(out["hover_alt_err_cm"]) > j["max_alt_err_cm"]:
                    problems.append(f"hover height off by {out['hover_alt_err_cm']} cm (limit {j['max_alt_err_cm']})")
                if out["hover_pos_err_cm"] > j["max_pos_err_cm"]:
                    problems.append(f"hover {out['hover_pos_err_cm']} cm from the take-off point "
                                    f"(limit {j['max_pos_err_cm']})")
            if out["hover_s"] is None:
                problems.append("no hover duration (no 'land' phase after 'hover')")
            elif not sweep and out["hover_wall_s"] < scenario.mission["hover_s"] - 0.5:
                problems.append(f"hovered {out['hover_wall_s']} s (wall clock; {out['hover_s']} s simulated) "
                                f"of {scenario.mission['hover_s']} s")
            if gcs is not None:
                e = out["ekf_err_cm"]
                if e is None:
                    problems.append("no EKF2 estimate over the hover (GCS link silent?)")
                elif e["median"] > j["max_ekf_err_cm"]:
                    problems.append(f"EKF2 position {e['median']} cm from the truth (median; limit {j['max_ekf_err_cm']})")
    if problems:
        out["reason"] = "; ".join(problems)
    else:
        out["outcome"] = "success"
        out["reason"] = "all checks passed"
    return out


# ---- the grasp mission's figures ----------------------------------------------------------------

def axis_error_deg(bottle_axis, grip_approach, grip_axis) -> float | None:
    """The wrist's error against the bottle (deg, 0-90; an axis has no direction, so the angle is
    π-periodic): the angle, about the gripper's approach axis, between the bottle's axis and the
    gripper's axis (the line in the fingers' plane across the approach, world.gripper_axes_ned).
    It is how far the wrist must turn to put the bottle's axis in the fingers' plane: a bottle
    along the fingers is gripped whatever its angle within that plane."""
    a, x, z = (np.asarray(v, float) for v in (bottle_axis, grip_approach, grip_axis))
    na, nx, nz = np.linalg.norm(a), np.linalg.norm(x), np.linalg.norm(z)
    if min(na, nx, nz) < 1e-9:
        return None
    a, x, z = a / na, x / nx, z / nz
    ap = a - float(a @ x) * x  # the bottle's axis seen along the approach
    if np.linalg.norm(ap) < 1e-6:
        return 90.0  # the bottle points along the approach: no wrist angle puts it across the fingers
    y = np.cross(z, x)
    return round(math.degrees(math.atan2(abs(float(ap @ y)), abs(float(ap @ z)))), 2)


def _close_times_from_truth(rows) -> list[float]:
    """Times the gripper's command went from open to closed (truth rows with "grasp")."""
    out = []
    prev = None
    for r in rows:
        closed = r["grasp"]["grip_cmd"] < GRIP_CLOSED_BELOW
        if closed and prev is False:
            out.append(r["t"])
        prev = closed
    return out


def _row_at(rows, t: float):
    """The first row at or after t (the last row if t is past the end)."""
    tt = [r["t"] for r in rows]
    i = int(np.searchsorted(tt, t - 1e-9))
    return rows[min(i, len(rows) - 1)]


def vio_to_world_ned(truth_row, target_local_ned, rot_xy: np.ndarray) -> np.ndarray:
    """A point in PX4's local frame (the VIO's: EKF2 fuses the VIO in it; the daemon's setpoints
    and target estimates are in it) into the world's NED, by the vehicle's two positions in the
    truth row (``p`` world, ``p_vio_ned`` the same point in the VIO's frame) and the frame's yaw."""
    t = np.asarray(target_local_ned, float)
    if "p_vio_ned" not in truth_row:
        return t  # no VIO frame in the log (the stand-in's log): the frames are taken as equal
    p, pv = np.asarray(truth_row["p"], float), np.asarray(truth_row["p_vio_ned"], float)
    out = p + (t - pv)
    out[:2] = p[:2] + rot_xy @ (t[:2] - pv[:2])
    return out


def _both_fingers_until(rows, i: int, j: int) -> int:
    """The first row in [i, j) where both fingers had been off the bottle (finger mask not 3) for
    longer than HELD_GAP_S; j if they stayed on."""
    gap_from = None
    for k in range(i, j):
        if rows[k]["grasp"]["fingers"] == 3:
            gap_from = None
        elif gap_from is None:
            gap_from = rows[k]["t"]
        if gap_from is not None and rows[k]["t"] - gap_from > HELD_GAP_S:
            return k
    return j


def grasp_figures(truth, events, drop_zone_ned_m=None, drop_zone_radius_m: float = 0.3) -> dict:
    """The grasp mission's figures from the truth log (rows with "grasp", world.grasp_state) and
    the daemon's events (each with "_wall"):

    grasped: the bottle left its support with the gripper (held: both fingers on it, off the cube
      and the floor) and stayed held (finger gaps up to HELD_GAP_S) until the gripper was
      commanded open, for at least HELD_MIN_S. None without grasp rows.
    dropped_in_zone: at the end the bottle is at rest (moved < REST_TOL_M over REST_WINDOW_S), not
      touched by a finger and within drop_zone_radius_m of drop_zone_ned_m horizontally (None
      without a drop zone).
    theta_err_deg: axis_error_deg at the moment of the close: the daemon's {"event": "grasp",
      "what": "close"} if it sent one, else the truth's command going closed; of several closes
      (retries), the last one before the bottle was first held, or the last one of all.
    target_pos_err_cm: the localization error at the close, cm: the daemon's target relative to
      the vehicle as it believes both (the close event's "target_ned_m" minus its "vehicle_ned_m",
      PX4's estimate) against the bottle's centre (the middle of its axis) relative to the
      vehicle's true position, the frames' yaw removed. What the grasp depends on; the vehicle's
      own estimation error (EKF2, VIO drift) is not in it. None without both fields.
    target_abs_err_cm: the close event's "target_ned_m" mapped into the world against the bottle's
      centre, cm: the localization error plus the vehicle's own position error.
    mission_time_s: the first daemon event to mission_end (simulated s)."""
    out = dict.fromkeys(GRASP_KEYS)
    if truth and events:
        t_start = wall_to_sim(truth, events[0]["_wall"])
        end = [e for e in events if e.get("event") == "mission_end"]
        if end and t_start is not None:
            out["mission_time_s"] = round(wall_to_sim(truth, end[-1]["_wall"]) - t_start, 2)
    rows = [r for r in truth or [] if "grasp" in r]
    if not rows:
        return out
    # held from leaving the support to the release (the command going open again). While the
    # fingers squeeze, the bottle flickers between held and on the cube (the first real-PX4 grasp
    # flight: for 0.5 s before the lift); it has left its support at the last such contact.
    i_first = next((i for i, r in enumerate(rows) if r["grasp"]["held"]), None)
    i0 = i_first
    if i_first is not None:
        # the release: the command going open again after it was closed. The fingers can touch
        # the 6.5 cm bottle while the closing command is still above half open (CI, stop 29:
        # held 2 rows before the command passed 0.5, judged a 0.02 s grasp).
        closed = next((k for k in range(i_first, len(rows)) if rows[k]["grasp"]["grip_cmd"] < GRIP_CLOSED_BELOW),
                      len(rows))
        j = next((k for k in range(closed + 1, len(rows)) if rows[k]["grasp"]["grip_cmd"] >= GRIP_CLOSED_BELOW),
                 len(rows))
        # contacts where it stood: the squeeze; so is one while both fingers have stayed on it
        # since (a lift that drags it across the cube's top: a 50%-CPU-hog flight touched down
        # 2.8 cm away, fingers on, and carried it to the bin); one after it moved away out of the
        # fingers is a put-down (judged below)
        p0 = np.asarray(rows[i_first]["grasp"]["bottle_p"])
        gripped_to = _both_fingers_until(rows, i_first, j)
        on_support = [k for k in range(i_first, j)
                      if (rows[k]["grasp"]["on_cube"] or rows[k]["grasp"]["taped"])
                      and ((k < gripped_to and rows[k]["grasp"]["fingers"] == 3)
                           or float(np.linalg.norm(np.asarray(rows[k]["grasp"]["bottle_p"]) - p0)) < SQUEEZE_TOL_M)]
        if on_support:
            i0 = next((k for k in range(on_support[-1] + 1, j) if rows[k]["grasp"]["held"]), None)
    if i0 is None:
        out["grasped"] = False
    else:
        t_held = rows[i0]["t"]
        ok, gap_from = True, None
        for r in rows[i0:j]:
            g = r["grasp"]
            if g["on_floor"] or g["on_cube"] or g["taped"]:
                ok = False  # back on a support before the release: dropped or put down
                break
            if g["held"]:
                gap_from = None
            elif gap_from is None:
                gap_from = r["t"]
            elif r["t"] - gap_from > HELD_GAP_S:
                ok = False  # slipped out of the fingers
                break
        t_release = rows[j]["t"] if j < len(rows) else rows[-1]["t"]
        out["grasped"] = ok and t_release - t_held >= HELD_MIN_S
    # the moment of the close
    close_evs = [(wall_to_sim(truth, e["_wall"]), e) for e in events or []
                 if e.get("event") == "grasp" and e.get("what") == "close"]
    closes = close_evs or [(t, None) for t in _close_times_from_truth(rows)]
    if closes:
        t_first_held = rows[i_first]["t"] if i_first is not None else math.inf
        before = [c for c in closes if c[0] is not None and c[0] <= t_first_held]
        t_close, ev = (before or closes)[-1]
        if t_close is not None:
            row = _row_at(rows, t_close)
            g = row["grasp"]
            out["theta_err_deg"] = axis_error_deg(g["bottle_axis"], g["grip_approach"], g["grip_axis"])
            tgt = _vec3(ev.get("target_ned_m")) if ev else None
            veh = _vec3(ev.get("vehicle_ned_m")) if ev else None
            rot = vio_to_world_xy(truth)
            if tgt is not None:
                world = vio_to_world_ned(row, tgt, rot)
                out["target_abs_err_cm"] = round(float(np.linalg.norm(world - np.asarray(g["bottle_p"]))) * 100, 2)
            if tgt is not None and veh is not None:
                rel = tgt - veh
                rel[:2] = rot @ rel[:2]
                true_rel = np.asarray(g["bottle_p"], float) - np.asarray(row["p"], float)
                out["target_pos_err_cm"] = round(float(np.linalg.norm(rel - true_rel)) * 100, 2)
    # at rest in the zone at the end
    if drop_zone_ned_m is not None:
        last = rows[-1]
        win = [r for r in rows if r["t"] >= last["t"] - REST_WINDOW_S]
        ps = np.array([r["grasp"]["bottle_p"] for r in win])
        at_rest = len(win) >= 2 and float(np.linalg.norm(ps.max(axis=0) - ps.min(axis=0))) < REST_TOL_M
        d = math.hypot(last["grasp"]["bottle_p"][0] - drop_zone_ned_m[0],
                       last["grasp"]["bottle_p"][1] - drop_zone_ned_m[1])
        out["dropped_in_zone"] = bool(at_rest and last["grasp"]["fingers"] == 0 and d <= drop_zone_radius_m)
    return out


def _vec3(v) -> np.ndarray | None:
    """A JSON [x, y, z] of numbers as an array, else None."""
    if (isinstance(v, list) and len(v) == 3
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
        return np.asarray(v, float)
    return None


def vio_to_world_xy(truth) -> np.ndarray:
    """The 2×2 rotation from the VIO's (so PX4's local) frame to the world's, fitted to the truth
    log's two views of the same positions (``p`` and ``p_vio_ned``; Kabsch in the plane)."""
    if not truth or "p_vio_ned" not in truth[0]:
        return np.eye(2)
    a = np.array([r["p_vio_ned"][:2] for r in truth])
    b = np.array([r["p"][:2] for r in truth])
    a, b = a - a.mean(axis=0), b - b.mean(axis=0)
    h = a.T @ b
    angle = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s_ = math.cos(angle), math.sin(angle)
    return np.array([[c, -s_], [s_, c]])


def ekf_error_cm(truth, local_positions, t0: float, t1: float, key: str = "p_vio_ned") -> dict | None:
    """EKF2's LOCAL_POSITION_NED against the truth in the VIO's frame (PX4's local frame), over
    [t0, t1]; both clocks are the simulation's (lockstep). With key "p_vio_drifted_ned": against
    what the VIO believes (its drift included), i.e. EKF2's own fusion error."""
    est = [r for r in local_positions if t0 <= r["t"] <= t1]
    if len(est) < 5 or key not in truth[0]:
        return None
    tt = np.array([r["t"] for r in truth])
    pv = np.array([r[key] for r in truth])
    errs = []
    for r in est:
        truth_p = np.array([np.interp(r["t"], tt, pv[:, k]) for k in range(3)])
        errs.append(float(np.linalg.norm(np.array(r["p"]) - truth_p)))
    e = np.array(errs) * 100
    return {"median": round(float(np.median(e)), 2), "p95": round(float(np.percentile(e, 95)), 2), "n": len(e)}


def px4_failsafe_summary(truth, t_kill, heartbeats) -> dict:
    """What real PX4 did after the daemon died, from its heartbeats (GCS link) and the truth."""
    after_hb = [h for h in heartbeats if truth and t_kill is not None
                and wall_to_sim(truth, h["wall"]) is not None and wall_to_sim(truth, h["wall"]) >= t_kill]
    modes = []
    for h in after_hb:
        name = PX4_MODE_NAMES.get((h["main"], h["sub"]), f"{h['main']}/{h['sub']}")
        if not modes or modes[-1][1] != name:
            modes.append((round(wall_to_sim(truth, h["wall"]) - t_kill, 2), name))
    after = [r for r in truth if t_kill is not None and r["t"] >= t_kill]
    land_at = next((t for t, name in modes if name in ("land", "descend")), None)
    min_z = max((-r["p"][2] for r in after), default=0.0)
    vz_max = max((r["v"][2] for r in after), default=0.0)
    touchdown = next((r["t"] - t_kill for r in after if r["on_ground"]), None)
    return {
        "killed_at_s": t_kill,
        "modes": modes,
        "land_after_s": land_at,
        "touchdown_after_s": round(touchdown, 2) if touchdown is not None else None,
        "landed_by_autopilot": bool(after) and after[-1]["on_ground"] and not after[-1]["armed"],
        "max_descent_mps": round(vz_max, 2),
        "max_height_after_m": round(min_z, 2),
    }


PX4_MODE_NAMES = {(1, 0): "manual", (2, 0): "altctl", (3, 0): "posctl", (6, 0): "offboard", (7, 0): "stabilized",
                  (4, 2): "takeoff", (4, 3): "hold", (4, 4): "mission", (4, 5): "rtl", (4, 6): "land",
                  (4, 1): "ready", (4, 9): "precland", (10, 0): "termination"}


def failsafe_summary(truth, t_kill) -> dict:
    """What the autopilot did after the daemon died: hold (AUTO.LOITER) then land, by the truth log."""
    after = [r for r in truth if t_kill is not None and r["t"] >= t_kill]
    hold = [r for r in after if r["mode"] == [4, 3] and r["armed"]]
    land = [r for r in after if r["mode"] == [4, 6]]
    min_z = max((-r["p"][2] for r in after), default=0.0)
    vz_max = max((r["v"][2] for r in after), default=0.0)
    return {
        "killed_at_s": t_kill,
        "held": bool(hold),
        "hold_s": round(hold[-1]["t"] - hold[0]["t"], 2) if hold else 0.0,
        "landed_by_autopilot": bool(land) and bool(after) and after[-1]["on_ground"] and not after[-1]["armed"],
        "max_descent_mps": round(vz_max, 2),
        "max_height_after_m": round(min_z, 2),
    }


def run(scenario_path: str, autopilot: str | None = None, log_dir: str | None = None,
        daemon_bin: str | None = None, via_mavproxy: bool = False, sim_autopilot: str | None = None,
        min_realtime_factor: float | None = None) -> dict:
    """Fly and judge one scenario; with via_mavproxy, MAVProxy routes between autopilot and daemon.

    ``autopilot`` names an external autopilot (udp:HOST:PORT, not judged); otherwise the simulator
    flies ``sim_autopilot`` (default: the scenario's, real PX4). ``min_realtime_factor`` replaces
    the scenario's floor (the tests judge behaviour below real time; see sitl/README.md)."""
    scenario = load_scenario(scenario_path)
    if min_realtime_factor is not None:
        scenario.judge["min_realtime_factor"] = float(min_realtime_factor)
    logs = Path(log_dir or tempfile.mkdtemp(prefix=f"aerograsp-{scenario.name}-"))
    logs.mkdir(parents=True, exist_ok=True)
    vio_port = harness.free_udp_port()
    fl = scenario.faults
    # the VIO reaches the daemon through a relay when a fault cuts, freezes or moves it there
    vio_jumps = [(after, faults.VioJump(jump_m, flagged=False), "vio_jump") for after, jump_m in fl["vio_jumps"]]
    vio_jumps += [(after, faults.VioJump(jump_m, flagged=True), "vio_reset") for after, jump_m in fl["vio_resets"]]

    def jumped(data: bytes) -> bytes:
        for _, j, _ in vio_jumps:
            data = j(data)
        return data
    vio_relay = (faults.UdpRelay(vio_port, transform=jumped if vio_jumps else None)
                 if (fl["vio_cuts"] or fl["vio_freezes"] or vio_jumps) else None)
    sim_vio_port = vio_relay.port if vio_relay else vio_port
    overrides = {section: dict(values) for section, values in scenario.daemon.items()}
    overrides.setdefault("mission", {}).update({"takeoff_alt_m": scenario.mission["takeoff_alt_m"],
                                                "hover_s": scenario.mission["hover_s"]})
    sim_ctx = None
    link_port = harness.free_udp_port()
    if autopilot:
        parse_udp_address(autopilot)
        link_port = 14540  # a real PX4 SITL sends its offboard stream to 14540
    binary = Path(daemon_bin) if daemon_bin else None
    # PX4 <-> daemon through something in between: MAVProxy, or the relay that cuts the link
    fc_relay_needed = bool(fl["fc_link_cuts"]) and not autopilot
    interposed = via_mavproxy or fc_relay_needed
    sim_remote_port = harness.free_udp_port() if interposed else link_port
    # the camera runs when something looks: the grasp mission, or the daemon's inline detector
    vision_on = bool(scenario.daemon.get("vision", {}).get("enabled", False))
    camera = scenario.mission["kind"] == "grasp" or vision_on
    if not autopilot:
        sim_ctx = harness.SimProcess(logs, scenario_path, mavlink_remote_port=sim_remote_port, vio_port=sim_vio_port,
                                     camera=camera, autopilot=sim_autopilot)
    killed = {}
    events: list[dict] = []
    rc = None
    ev_delay = None
    gcs = None
    router = None
    fc_relay = None
    windows: list[faults.Window] = []
    frame_relay = None
    if sim_ctx:
        sim_ctx.__enter__()
        if sim_ctx.real_px4:
            # PX4 sends to 14540+N; its system id is N+1, and the daemon is a component of it
            sim_remote_port = sim_ctx.remote_port
            if not interposed:
                link_port = sim_remote_port
            overrides.setdefault("link", {}).update({"sysid": sim_ctx.sysid, "autopilot_sysid": sim_ctx.sysid})
            gcs = harness.GcsMonitor(sim_ctx.gcs, sim_ctx.sysid)
        if camera and sim_ctx.ready.get("camera"):
            cam = sim_ctx.ready["camera"]
            if fl["camera_freezes"] or fl["camera_ghosts"] or fl["camera_rolls"]:
                frame_relay = faults.FrameRelay(int(str(cam).rsplit(":", 1)[1]))
                cam = f"127.0.0.1:{frame_relay.port}"
            overrides.setdefault("vision", {})["source"] = f"tcp:{cam}"
    try:
        router = harness.MavproxyProcess(logs, sim_remote_port, link_port) if via_mavproxy and sim_ctx else None
        if router:
            router.__enter__()
        if fc_relay_needed and sim_ctx and not via_mavproxy:
            fc_relay = faults.UdpRelay(link_port, listen_port=sim_remote_port)
        ptys = sim_ctx.ptys if sim_ctx else None
        with harness.DaemonProcess(logs, link_port, vio_port, binary=binary, overrides=overrides,
                                   ptys=ptys) as daemon:
            kill_after = fl.get("kill_daemon_after_hover_s")
            term_after = fl.get("term_daemon_after_hover_s")
            sysid = sim_ctx.sysid if sim_ctx and sim_ctx.real_px4 else 1
            for after, dur in fl["fc_link_cuts"]:
                if fc_relay:
                    windows.append(faults.relay_window("fc_link_cut", fc_relay, "cut", after, dur))
            for after, dur in fl["vio_cuts"]:
                windows.append(faults.relay_window("vio_cut", vio_relay, "cut", after, dur))
            for after, dur in fl["vio_freezes"]:
                windows.append(faults.relay_window("vio_freeze", vio_relay, "freeze", after, dur))
            for after, dur in fl["camera_freezes"]:
                if frame_relay:
                    windows.append(faults.relay_window("camera_freeze", frame_relay, "freeze", after, dur))
            for after, dur, shift_px in fl["camera_ghosts"]:
                if frame_relay:
                    windows.append(faults.relay_window("camera_ghost", frame_relay, "edit", after, dur,
                                                       edit=faults.ghost_edit(int(shift_px))))
            for after, dur, roll_deg in fl["camera_rolls"]:
                if frame_relay:
                    windows.append(faults.relay_window("camera_roll", frame_relay, "edit", after, dur,
                                                       edit=faults.roll_edit(roll_deg)))
            for after, jump, kind in vio_jumps:
                windows.append(faults.jump_window(kind, jump, after))
            for after, dur in fl["mavlink_garbage"]:
                windows.append(faults.sender_window(
                    "mavlink_garbage", lambda stop: faults.garbage_datagrams(stop, link_port), after, dur))
            for after, dur in fl["foreign_frames"]:
                windows.append(faults.sender_window(
                    "foreign_frames", lambda stop: faults.foreign_gcs(stop, link_port, sysid), after, dur))

            timers = []

            def on_event(ev):
                if ev.get("event") == "phase" and ev.get("phase") == "hover" and not timers:
                    if kill_after is not None:
                        def _kill():
                            killed["wall"] = time.time()
                            daemon.kill()
                        timers.append(threading.Timer(kill_after, _kill))
                    if term_after is not None:
                        def _term():
                            killed["term_wall"] = time.time()
                            daemon.proc.send_signal(signal.SIGTERM)
                        timers.append(threading.Timer(term_after, _term))
                    for timer in timers:
                        timer.daemon = True
                        timer.start()
                    timers.append(None)  # triggered once
                    for w in windows:
                        w.trigger()

            if not daemon.wait_link(15.0):
                print("run-scenario: the daemon did not report its autopilot link within 15 s; "
                      "starting the mission anyway", file=sys.stderr)
            # the vehicle sits on the ground after boot, as a real one does while PX4's estimator
            # settles (bounded: the truth log's clock is the simulation's)
            wait_until = scenario.mission["start_after_s"]
            deadline = time.monotonic() + wait_until * 2 + 10
            while sim_ctx and wait_until > 0 and time.monotonic() < deadline and sim_ctx.alive():
                truth = sim_ctx.truth()
                if truth and truth[-1]["t"] >= wait_until:
                    break
                time.sleep(0.2)
            try:
                rc, events = daemon.mission(scenario.mission["kind"], on_event, scenario.mission["timeout_s"])
            finally:
                for timer in timers:
                    if timer is not None:
                        timer.cancel()
            link_status = None
            if daemon.proc.poll() is None:
                try:
                    st = daemon.status()
                    ev_delay = find_key(st, "lag_ms")
                    link_status = st.get("link")
                except (OSError, ValueError, harness.HarnessError):
                    ev_delay = None
            # let the vehicle come to rest: landed and disarmed (by the daemon, or PX4's failsafe)
            deadline = time.monotonic() + END_WAIT_S
            while sim_ctx and time.monotonic() < deadline and sim_ctx.alive():
                truth = sim_ctx.truth()
                if truth and truth[-1]["on_ground"] and not truth[-1]["armed"]:
                    break
                time.sleep(0.5)
    finally:
        for w in windows:
            w.cancel()
        for relay in (fc_relay, vio_relay, frame_relay):
            if relay:
                relay.close()
        if router:
            router.__exit__(None, None, None)
        if gcs:
            gcs.close()
        if sim_ctx:
            sim_ctx.__exit__(None, None, None)
    if not sim_ctx:
        end = [e for e in events if e.get("event") == "mission_end"]
        ok = rc == 0 and bool(end) and end[-1].get("outcome") == "success"
        out = {"outcome": "success" if ok else "failed", "judged": False,
               "reason": "external autopilot: judged by the mission result only, no ground truth",
               "scenario": scenario.name, "phases": {}, "hover_std_cm": None, "max_tilt_deg": None,
               "crashed": None, "ev_delay_est_ms": ev_delay, "realtime_factor": None, "mission_rc": rc,
               "log_dir": str(logs)}
        if scenario.mission["kind"] == "grasp":
            out.update(dict.fromkeys(GRASP_KEYS))
        return out
    gcs_data = None
    if gcs is not None:
        gcs_data = {"heartbeats": gcs.heartbeats(), "local_positions": gcs.local_positions()}
        (logs / "px4_statustext.log").write_text("\n".join(gcs.statustexts()) + "\n")
        with open(logs / "px4_local_position.jsonl", "w") as f:
            for r in gcs_data["local_positions"]:
                f.write(json.dumps(r) + "\n")
    truth = sim_ctx.truth()
    out = judge(scenario, truth, events, rc, sim_ctx.stats or {}, killed.get("wall"), ev_delay, gcs_data,
                termed_at_wall=killed.get("term_wall"))
    out["log_dir"] = str(logs)
    out["daemon_link"] = link_status
    out["px4_restarts"] = (sim_ctx.stats or {}).get("px4_restarts") or []
    out["faults"] = []
    for w in windows:
        r = w.record()
        r["start_s"] = wall_to_sim(truth, r.pop("started_wall")) if r["started_wall"] else None
        r["end_s"] = wall_to_sim(truth, r.pop("stopped_wall")) if r["stopped_wall"] else None
        sent = getattr(w, "sent", None)
        if sent is not None:
            r["sent"] = sent()
        out["faults"].append(r)
    for name, relay in (("fc_relay", fc_relay), ("vio_relay", vio_relay), ("frame_relay", frame_relay)):
        if relay:
            out[name] = dict(relay.counts)
    if vio_jumps:
        out["vio_relay"]["moved"] = sum(j.changed for _, j, _ in vio_jumps)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="run-scenario", description="fly a scenario against the daemon and judge it")
    ap.add_argument("scenario", help="scenario TOML (see sitl/scenarios/)")
    ap.add_argument("--json", action="store_true", help="print the result as one compact JSON line")
    ap.add_argument("--autopilot", help="fly against this external autopilot (udp:HOST:PORT) instead of the "
                    "simulator's (not judged: no ground truth)")
    ap.add_argument("--standin", action="store_true", help="fly the Python PX4 stand-in instead of real PX4 SITL")
    ap.add_argument("--log-dir", help="keep logs here (default: a new temp dir)")
    ap.add_argument("--daemon", help="daemon binary (default: target/release/aerograsp or $AEROGRASP_BIN)")
    ap.add_argument("--via-mavproxy", action="store_true", help="route the autopilot link through MAVProxy")
    args = ap.parse_args(argv)
    try:
        result = run(args.scenario, args.autopilot, args.log_dir, args.daemon, args.via_mavproxy,
                     "standin" if args.standin else None)
    except (ScenarioError, ValueError) as e:
        print(f"run-scenario: {e}", file=sys.stderr)
        return 2
    except harness.HarnessError as e:
        print(f"run-scenario: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0 if result["outcome"] == "success" else 1


if __name__ == "__main__":
    harness.exit_on_sigterm()
    sys.exit(main())
