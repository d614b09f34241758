"""`sitl/run-scenario SCENARIO.toml [--json] [--autopilot ADDR]`: fly one scenario and judge it.

Starts the simulator (unless --autopilot names a real PX4 SITL) and the release daemon on free
ports with a temporary config, triggers the mission with `aerograsp mission start --watch`, applies
the scenario's faults, judges the flight by the simulator's ground truth, and prints one JSON
object. Its keys are a contract, documented in sitl/README.md:

    outcome "success" | "failed", reason, judged, scenario, phases {name: sim time s},
    hover_std_cm {x, y, z}, max_tilt_deg, crashed, ev_delay_est_ms, realtime_factor,
    mission_rc, failsafe {...} (fault scenarios), log_dir

Exit status: 0 success, 1 failed, 2 the run could not be set up (bad scenario, no daemon binary).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from . import harness
from .px4.link import parse_udp_address
from .scenario import ScenarioError, load_scenario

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


def judge(scenario, truth, events, mission_rc, stats, killed_at_wall, ev_delay_ms) -> dict:
    j = scenario.judge
    out = {"outcome": "failed", "reason": "", "judged": True, "scenario": scenario.name, "phases": {},
           "hover_std_cm": None, "max_tilt_deg": None, "crashed": None, "ev_delay_est_ms": ev_delay_ms,
           "realtime_factor": stats.get("realtime_factor") if stats else None, "mission_rc": mission_rc}
    for ev in events:
        if ev.get("event") == "phase" and ev.get("phase") not in out["phases"]:
            out["phases"][ev["phase"]] = wall_to_sim(truth, ev["_wall"])
    if not truth:
        out["reason"] = "no ground truth recorded (simulator died?)"
        return out
    out["crashed"] = any(r["crashed"] for r in truth)
    out["max_tilt_deg"] = round(max(r["tilt_deg"] for r in truth), 2)
    ph = out["phases"]
    if "hover" in ph and ph["hover"] is not None:
        t0 = ph["hover"] + HOVER_SETTLE_S
        ends = [t for name, t in ph.items() if name in ("land", "landed") and t is not None and t > t0]
        t1 = min(ends) if ends else None
        if killed_at_wall is not None:
            t1 = min(t1 or math.inf, wall_to_sim(truth, killed_at_wall))
        if t1 is None:
            t1 = truth[-1]["t"]
        win = np.array([r["p"] for r in truth if t0 <= r["t"] <= t1])
        if len(win) > 10:
            sd = win.std(axis=0) * 100
            out["hover_std_cm"] = {"x": round(float(sd[0]), 2), "y": round(float(sd[1]), 2),
                                   "z": round(float(sd[2]), 2)}
    last = truth[-1]
    landed_disarmed = last["on_ground"] and not last["armed"]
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
    if killed_at_wall is not None:
        fs = failsafe_summary(truth, wall_to_sim(truth, killed_at_wall))
        out["failsafe"] = fs
        if not fs["held"]:
            problems.append("no hold after the daemon died")
        if not fs["landed_by_autopilot"]:
            problems.append("the autopilot did not land after the hold")
    else:
        end = [e for e in events if e.get("event") == "mission_end"]
        if mission_rc != 0:
            problems.append(f"mission exited with {mission_rc}")
        if end and end[-1].get("outcome") != "success":
            problems.append(f"mission ended {end[-1].get('outcome')}: {end[-1].get('reason', '')}")
        if scenario.mission["kind"] == "hover":
            sd = out["hover_std_cm"]
            if sd is None:
                problems.append("no hover window (no 'hover' phase event)")
            else:
                lim = j["max_hover_std_cm"]
                bad = [f"{k} {v} cm" for k, v in sd.items() if v > lim]
                if bad:
                    problems.append(f"hover σ over {lim} cm: {', '.join(bad)}")
    if problems:
        out["reason"] = "; ".join(problems)
    else:
        out["outcome"] = "success"
        out["reason"] = "all checks passed"
    return out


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
        daemon_bin: str | None = None, via_mavproxy: bool = False) -> dict:
    """Fly and judge one scenario; with via_mavproxy, MAVProxy routes between autopilot and daemon."""
    scenario = load_scenario(scenario_path)
    logs = Path(log_dir or tempfile.mkdtemp(prefix=f"aerograsp-{scenario.name}-"))
    logs.mkdir(parents=True, exist_ok=True)
    link_port = harness.free_udp_port()
    vio_port = harness.free_udp_port()
    overrides = {"mission": {"takeoff_alt_m": scenario.mission["takeoff_alt_m"],
                             "hover_s": scenario.mission["hover_s"]}}
    if autopilot:
        parse_udp_address(autopilot)
        link_port = 14540  # a real PX4 SITL sends its offboard stream to 14540
    binary = Path(daemon_bin) if daemon_bin else None
    sim_remote_port = harness.free_udp_port() if via_mavproxy else link_port
    sim_ctx = harness.SimProcess(logs, scenario_path, mavlink_remote_port=sim_remote_port, vio_port=vio_port,
                                 camera=scenario.mission["kind"] == "grasp") if not autopilot else None
    router = harness.MavproxyProcess(logs, sim_remote_port, link_port) if via_mavproxy and sim_ctx else None
    killed = {}
    events: list[dict] = []
    rc = None
    ev_delay = None
    if sim_ctx:
        sim_ctx.__enter__()
    try:
        if router:
            router.__enter__()
        with harness.DaemonProcess(logs, link_port, vio_port, binary=binary, overrides=overrides) as daemon:
            kill_after = scenario.faults.get("kill_daemon_after_hover_s")

            timers = []

            def on_event(ev):
                if kill_after is not None and ev.get("event") == "phase" and ev.get("phase") == "hover" and not timers:
                    def _kill():
                        killed["wall"] = time.time()
                        daemon.kill()
                    timer = threading.Timer(kill_after, _kill)
                    timer.daemon = True
                    timers.append(timer)
                    timer.start()

            if not daemon.wait_link(15.0):
                print("run-scenario: the daemon did not report its autopilot link within 15 s; "
                      "starting the mission anyway", file=sys.stderr)
            try:
                rc, events = daemon.mission(scenario.mission["kind"], on_event, scenario.mission["timeout_s"])
            finally:
                for timer in timers:
                    timer.cancel()
            if daemon.proc.poll() is None:
                try:
                    ev_delay = find_key(daemon.status(), "lag_ms")
                except (OSError, ValueError, harness.HarnessError):
                    ev_delay = None
            # let the vehicle come to rest: landed and disarmed (by the daemon, or PX4's failsafe)
            deadline = time.monotonic() + END_WAIT_S
            while sim_ctx and time.monotonic() < deadline:
                truth = sim_ctx.truth()
                if truth and truth[-1]["on_ground"] and not truth[-1]["armed"]:
                    break
                time.sleep(0.5)
    finally:
        if router:
            router.__exit__(None, None, None)
        if sim_ctx:
            sim_ctx.__exit__(None, None, None)
    if not sim_ctx:
        end = [e for e in events if e.get("event") == "mission_end"]
        ok = rc == 0 and bool(end) and end[-1].get("outcome") == "success"
        return {"outcome": "success" if ok else "failed", "judged": False,
                "reason": "external autopilot: judged by the mission result only, no ground truth",
                "scenario": scenario.name, "phases": {}, "hover_std_cm": None, "max_tilt_deg": None,
                "crashed": None, "ev_delay_est_ms": ev_delay, "realtime_factor": None, "mission_rc": rc,
                "log_dir": str(logs)}
    out = judge(scenario, sim_ctx.truth(), events, rc, sim_ctx.stats or {}, killed.get("wall"), ev_delay)
    out["log_dir"] = str(logs)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="run-scenario", description="fly a scenario against the daemon and judge it")
    ap.add_argument("scenario", help="scenario TOML (see sitl/scenarios/)")
    ap.add_argument("--json", action="store_true", help="print the result as one compact JSON line")
    ap.add_argument("--autopilot", help="use this autopilot (udp:HOST:PORT, a real PX4 SITL) instead of the stand-in")
    ap.add_argument("--log-dir", help="keep logs here (default: a new temp dir)")
    ap.add_argument("--daemon", help="daemon binary (default: target/release/aerograsp or $AEROGRASP_BIN)")
    ap.add_argument("--via-mavproxy", action="store_true", help="route the autopilot link through MAVProxy")
    args = ap.parse_args(argv)
    try:
        result = run(args.scenario, args.autopilot, args.log_dir, args.daemon, args.via_mavproxy)
    except (ScenarioError, ValueError) as e:
        print(f"run-scenario: {e}", file=sys.stderr)
        return 2
    except harness.HarnessError as e:
        print(f"run-scenario: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0 if result["outcome"] == "success" else 1


if __name__ == "__main__":
    sys.exit(main())
