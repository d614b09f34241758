"""`sitl/run-faults [--cells a,b] [--log-dir DIR] [--daemon BIN] [--min-realtime-factor F] [--json]`:
the fault matrix. Each cell flies one mission on real PX4 with one fault injected, judges it by
the simulator's ground truth and the daemon's journal, and the table (cell, expected reaction,
observed, pass/fail) is printed at the end. Exit status 1 when any cell fails (a cell whose run
could not be judged, e.g. below the real-time floor, fails too: rerun it with --cells).

Every cell must end safe: on the ground and disarmed, not crashed, tilt within the scenario's
limit, the fault's reaction in the daemon's journal or in PX4's; and then what its row expects
(the mission completes through a fault it should ride out; it ends, not successfully, through
one it cannot).

This module owns the cells and their checks; flying, injecting (faults.py) and judging one
flight stay in run_scenario.py.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import harness, run_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def _safe_end(out: dict) -> list[str]:
    problems = []
    if not out.get("judged", False):
        problems.append(f"not judged: {out.get('reason')}")
    if out.get("crashed"):
        problems.append("crashed")
    if out.get("max_tilt_deg") is not None and out["max_tilt_deg"] > 35.0:
        problems.append(f"tilted {out['max_tilt_deg']}°")
    if not out.get("landed_disarmed"):
        problems.append("did not end landed and disarmed")
    return problems


def _log(out: dict, name: str) -> str:
    try:
        return (Path(out["log_dir"]) / name).read_text(errors="replace")
    except (KeyError, OSError):
        return ""


def _mission_completes(out: dict) -> list[str]:
    end = out.get("mission_end") or {}
    if end.get("outcome") != "success":
        return [f"mission ended {end.get('outcome')}: {end.get('reason')}"]
    return []


def _mission_ends_unsuccessful(out: dict) -> list[str]:
    end = out.get("mission_end")
    if end is None:
        return ["no mission_end in the journal"]
    if end["outcome"] == "success":
        return ["the mission reported success through a fault it cannot have ridden out"]
    return []


def _stat(out: dict, key: str) -> int:
    stats = (out.get("daemon_link") or {}).get("stats") or {}
    return int(stats.get(key) or 0)


def _journal_has(out: dict, *needles: str) -> list[str]:
    log = _log(out, "daemon.log")
    missing = [n for n in needles if n not in log]
    return [f"daemon journal lacks {n!r}" for n in missing]


def _px4_came_back(out: dict) -> list[str]:
    restarts = out.get("px4_restarts") or []
    if not restarts:
        return ["PX4 was never restarted (no px4_restarts in the simulator's record)"]
    return [f"PX4 cut at t={r['at_s']} s did not connect again" for r in restarts if r.get("connected_s") is None]


def fault_drift_cm(out: dict) -> float | None:
    """Largest true distance (cm) from where the vehicle was when the first fault window opened,
    from then until 2 s after it closed (what a lost or frozen aid let it wander)."""
    windows = [w for w in out.get("faults") or [] if w.get("start_s") is not None]
    if not windows:
        return None
    t0 = windows[0]["start_s"]
    t1 = (windows[0]["end_s"] or t0) + 2.0
    try:
        rows = [json.loads(line) for line in open(Path(out["log_dir"]) / "truth.jsonl")]
    except (KeyError, OSError, ValueError):
        return None
    win = [r["p"] for r in rows if t0 <= r["t"] <= t1]
    if not win:
        return None
    p0 = win[0]
    return round(max(sum((a - b) ** 2 for a, b in zip(p, p0)) ** 0.5 for p in win) * 100, 1)


def _drift_within(limit_cm: float):
    def check(out: dict) -> list[str]:
        d = out.get("fault_drift_cm")
        if d is None:
            return ["no drift figure (no fault window or no truth)"]
        return [] if d <= limit_cm else [f"drifted {d} cm during the fault (limit {limit_cm})"]
    return check


def _held_through_jump(limit_cm: float, over_s: float = 8.0):
    """The vehicle's true horizontal move from where it was at the first fault (a VIO jump) over
    the next ``over_s``: the aid moved, the vehicle must not follow it."""
    def check(out: dict) -> list[str]:
        windows = [w for w in out.get("faults") or [] if w.get("start_s") is not None]
        if not windows:
            return ["the jump never happened (no fault window started)"]
        t0 = windows[0]["start_s"]
        try:
            rows = [json.loads(line) for line in open(Path(out["log_dir"]) / "truth.jsonl")]
        except (KeyError, OSError, ValueError):
            return ["no truth log"]
        win = [r["p"] for r in rows if t0 <= r["t"] <= t0 + over_s and not r.get("on_ground")]
        if not win:
            return ["no airborne truth after the jump"]
        moved = max(((p[0] - win[0][0]) ** 2 + (p[1] - win[0][1]) ** 2) ** 0.5 for p in win) * 100
        out["fault_drift_cm"] = round(moved, 1)
        if moved > limit_cm:
            return [f"followed the jump: moved {moved:.1f} cm in {over_s:.0f} s (limit {limit_cm})"]
        return []
    return check


def _closed_on_the_bottle(max_theta_err_deg: float, max_target_err_cm: float):
    """Where the gripper closed, it closed on the real bottle: the daemon's target estimate at the
    close within ``max_target_err_cm`` of the bottle's true centre, the wrist within
    ``max_theta_err_deg`` of its true axis. No close at all passes (the bottle is then judged by
    ``_bottle_not_knocked``)."""
    def check(out: dict) -> list[str]:
        problems = []
        target, theta = out.get("target_pos_err_cm"), out.get("theta_err_deg")
        if target is not None and target > max_target_err_cm:
            problems.append(f"closed {target} cm from the bottle (> {max_target_err_cm})")
        if theta is not None and theta > max_theta_err_deg:
            problems.append(f"closed with the wrist {theta}° off the bottle (> {max_theta_err_deg})")
        return problems
    return check


def _bottle_not_knocked(out: dict) -> list[str]:
    """The bottle ends grasped (and delivered) or where it stood: never knocked off the cube."""
    if out.get("grasped"):
        return []
    try:
        rows = [json.loads(line) for line in open(Path(out["log_dir"]) / "truth.jsonl")]
    except (KeyError, OSError, ValueError):
        return ["no truth log"]
    g = [r["grasp"] for r in rows if "grasp" in r]
    if not g:
        return ["no grasp rows in the truth log"]
    moved = sum((a - b) ** 2 for a, b in zip(g[-1]["bottle_p"], g[0]["bottle_p"])) ** 0.5
    if not g[-1]["on_cube"] or moved > 0.05:
        return [f"the bottle was knocked: {moved * 100:.0f} cm from where it stood, "
                f"{'on the cube' if g[-1]['on_cube'] else 'off the cube'}"]
    return []


def _observed(out: dict) -> str:
    end = out.get("mission_end") or {}
    bits = [f"mission {end.get('outcome', 'no end')}"]
    if end.get("reason"):
        bits.append(str(end["reason"])[:90])
    bits.append("landed+disarmed" if out.get("landed_disarmed") else "NOT landed+disarmed")
    if out.get("fault_drift_cm") is not None:
        bits.append(f"drift {out['fault_drift_cm']} cm")
    fs = out.get("failsafe")
    if fs:
        bits.append(f"PX4 landed by itself, {fs.get('max_descent_mps')} m/s max descent")
    return "; ".join(bits)


@dataclass
class Cell:
    name: str
    base: str
    faults: dict
    expected: str
    checks: list = field(default_factory=list)
    # keys for the base's [arm] table (the devices' emulators: a silent servo, GY-53 garbage)
    arm: dict = field(default_factory=dict)

    def scenario_text(self) -> str:
        text = (SCENARIOS / self.base).read_text()
        if self.arm:
            keys = "".join(f"{k} = {json.dumps(v)}\n" for k, v in self.arm.items())
            # into the base's [arm] table: a second one is not TOML
            text = text.replace("\n[arm]\n", "\n[arm]\n" + keys, 1) if "\n[arm]\n" in text \
                else text + "\n[arm]\n" + keys
        if self.faults:
            text += "\n[faults]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in self.faults.items())
        return text


def _cells() -> list[Cell]:
    return [
        Cell("fc_link_cut_short", "hover.toml", {"fc_link_cuts": [[5.0, 0.3]]},
             "PX4 and the daemon ride out 0.3 s (under COM_OF_LOSS_T, the link timeout and the position age bound): mission completes",
             [_mission_completes]),
        Cell("fc_link_cut_long", "hover.toml", {"fc_link_cuts": [[5.0, 5.0]]},
             "PX4 lands on the lost offboard stream; the daemon loses the link and ends the mission unsuccessfully",
             [_mission_ends_unsuccessful, lambda o: _journal_has(o, "heartbeat lost")]),
        Cell("vio_cut_short", "hover.toml", {"vio_cuts": [[5.0, 0.5]]},
             "EKF2 dead-reckons through 0.5 s without vision: mission completes",
             [_mission_completes]),
        Cell("vio_cut_long", "hover.toml", {"vio_cuts": [[5.0, 8.0]]},
             "the VIO goes stale; the position is lost; the vehicle is landed (daemon or PX4 failsafe)",
             [_mission_ends_unsuccessful, lambda o: _journal_has(o, "vio: stale")]),
        Cell("vio_frozen", "hover.toml", {"vio_freezes": [[5.0, 3.0]]},
             "a VIO repeating one pose is refused as stale, not fused as a vehicle that stopped; "
             "the vehicle dead-reckons (drift <= 25 cm; 54.5 cm when it was fused) or is landed",
             [lambda o: _journal_has(o, "vio: stale", "a frozen or replayed VIO"), _drift_within(25.0)]),
        Cell("vio_jump", "hover.toml", {"vio_jumps": [[5.0, 1.0]]},
             "a 1 m VIO jump it did not flag: the daemon signals it to PX4 as a reset, and the vehicle "
             "stays where it is (true move <= 30 cm over 8 s) instead of flying 1 m to the old target",
             [lambda o: _journal_has(o, "vio: reset"), _held_through_jump(30.0)]),
        Cell("vio_reset", "hover.toml", {"vio_resets": [[5.0, 1.0]]},
             "a 1 m VIO jump flagged with reset_counter: passed on as a reset, and the vehicle stays "
             "where it is (true move <= 30 cm over 8 s)",
             [lambda o: _journal_has(o, "vio: reset"), _held_through_jump(30.0)]),
        Cell("camera_freeze", "grasp-vertical.toml", {"camera_freezes": [[6.0, 4.0]]},
             "a camera repeating one frame for 4 s during the approach: its copies are refused, not "
             "placed with the vehicle's pose of the moment (a bottle that moves with the vehicle); "
             "the bottle is grasped or left standing",
             [lambda o: _journal_has(o, "a frozen or replayed camera"), _bottle_not_knocked]),
        Cell("camera_ghost", "grasp-vertical.toml", {"camera_ghosts": [[4.0, 20.0, 110]]},
             "from the first detection to the grasp every frame shows the bottle twice, its copy "
             "110 px aside (~0.35 m): the track stays on the bottle it found, the close is on the "
             "real one (target <= 5 cm, wrist <= 10°) or the bottle is left standing",
             [_bottle_not_knocked, _closed_on_the_bottle(10.0, 5.0)]),
        Cell("camera_roll", "grasp-vertical.toml", {"camera_rolls": [[14.0, 1.5, 40.0]]},
             "for 1.5 s as the vehicle creeps in, every frame is turned 40° about its centre (every "
             "box's angle 40° off, its place turned): gated off the track, the wrist goes to the "
             "bottle's true axis (<= 10°) or the bottle is left standing",
             [_bottle_not_knocked, _closed_on_the_bottle(10.0, 5.0)]),
        Cell("mavlink_garbage", "hover.toml", {"mavlink_garbage": [[2.0, 10.0]]},
             "random bytes on the link port are counted and skipped: mission completes",
             [_mission_completes,
              lambda o: [] if _stat(o, "malformed") + _stat(o, "skipped_bytes") > 0
              else ["the daemon counted no garbage (did the fault reach it?)"]]),
        Cell("foreign_frames", "hover.toml", {"foreign_frames": [[2.0, 10.0]]},
             "a sysid-42 GCS (forced disarm, setpoints) is ignored, never adopted: mission completes",
             [_mission_completes,
              lambda o: [] if _stat(o, "foreign") > 0 else ["the daemon counted no foreign frames"]]),
        Cell("daemon_sigterm", "hover.toml", {"term_daemon_after_hover_s": 5.0},
             "the stop request aborts the mission and the daemon lands before it exits",
             [_mission_ends_unsuccessful, lambda o: _journal_has(o, "stop requested with a mission running")]),
        Cell("daemon_sigkill", "hover_daemon_kill.toml", {},
             "PX4 lands by itself on the lost offboard stream (COM_OF_LOSS_T, COM_OBL_RC_ACT land)",
             [lambda o: [] if (o.get("failsafe") or {}).get("landed_by_autopilot")
              else ["PX4 did not land by itself"]]),
        Cell("px4_restart", "hover_px4_restart.toml", {},
             "PX4's power cut on the ground (3 s) before the mission: the daemon finds the restarted "
             "PX4 again (heartbeat lost, regained) and the mission then flies",
             [_mission_completes, _px4_came_back,
              lambda o: _journal_has(o, "link: autopilot heartbeat lost", "link: autopilot heartbeat regained")]),
        Cell("servo_silent", "arm-sweep.toml", {},
             "a servo that does not answer stops the mission before take-off; the vehicle never flies",
             [_mission_ends_unsuccessful], arm={"silent_servos": [2]}),
        Cell("gy53_garbage", "arm-sweep.toml", {},
             "a GY-53 sending garbage 30% of the time: bad frames are dropped, the DCS and the sweep go on",
             [_mission_completes], arm={"gy53_garbage_prob": 0.3}),
    ]


def _prepare(cell: Cell, path: Path) -> None:
    path.write_text(cell.scenario_text())


def run_cell(cell: Cell, log_dir: Path, daemon_bin, min_rtf) -> dict:
    log_dir.mkdir(parents=True, exist_ok=True)
    scenario = log_dir / "scenario.toml"
    _prepare(cell, scenario)
    t0 = time.monotonic()
    try:
        out = run_scenario.run(str(scenario), log_dir=str(log_dir / "flight"), daemon_bin=daemon_bin,
                               min_realtime_factor=min_rtf)
    except Exception as e:  # a cell that cannot fly is a failed cell, not a crashed matrix
        return {"cell": cell.name, "expected": cell.expected, "observed": f"run raised: {e}",
                "pass": False, "problems": [str(e)], "wall_s": round(time.monotonic() - t0, 1)}
    out["fault_drift_cm"] = fault_drift_cm(out)
    problems = _safe_end(out)
    for check in cell.checks:
        problems += check(out)
    return {"cell": cell.name, "expected": cell.expected, "observed": _observed(out), "pass": not problems,
            "problems": problems, "wall_s": round(time.monotonic() - t0, 1), "log_dir": out.get("log_dir"),
            "realtime_factor": out.get("realtime_factor"), "faults": out.get("faults"),
            "mission_end": out.get("mission_end"), "fault_drift_cm": out["fault_drift_cm"],
            "daemon_link_stats": (out.get("daemon_link") or {}).get("stats")}


def table(rows: list[dict]) -> str:
    lines = [f"{'cell':<18} {'result':<6} expected / observed"]
    for r in rows:
        lines.append(f"{r['cell']:<18} {'pass' if r['pass'] else 'FAIL':<6} expected: {r['expected']}")
        lines.append(f"{'':<25} observed: {r['observed']}")
        for p in r["problems"]:
            lines.append(f"{'':<25} problem:  {p}")
    passed = sum(r["pass"] for r in rows)
    lines.append(f"{passed} of {len(rows)} cells passed")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="run-faults", description="fly the fault matrix on real PX4")
    ap.add_argument("--cells", help="comma-separated cell names (default: all)")
    ap.add_argument("--list", action="store_true", help="list the cells and exit")
    ap.add_argument("--log-dir", help="where each cell's logs go (default: a temp dir)")
    ap.add_argument("--daemon", help="the aerograsp binary (default target/release/aerograsp)")
    ap.add_argument("--min-realtime-factor", type=float, default=0.6,
                    help="judge runs at or above this real-time factor (default 0.6)")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    a = ap.parse_args(argv)
    cells = _cells()
    if a.list:
        for c in cells:
            print(f"{c.name:<18} {c.expected}")
        return 0
    if a.cells:
        want = [n.strip() for n in a.cells.split(",") if n.strip()]
        unknown = [n for n in want if n not in {c.name for c in cells}]
        if unknown:
            print(f"run-faults: unknown cell(s) {', '.join(unknown)}; --list names them", file=sys.stderr)
            return 2
        cells = [c for c in cells if c.name in want]
    root = Path(a.log_dir or tempfile.mkdtemp(prefix="aerograsp-faults-"))
    rows = []
    for c in cells:
        print(f"run-faults: {c.name} ...", file=sys.stderr, flush=True)
        row = run_cell(c, root / c.name, a.daemon, a.min_realtime_factor)
        print(f"run-faults: {c.name}: {'pass' if row['pass'] else 'FAIL'} ({row['wall_s']} s)",
              file=sys.stderr, flush=True)
        rows.append(row)
        with open(root / "cells.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
    if a.json:
        print(json.dumps({"cells": rows, "passed": sum(r["pass"] for r in rows), "total": len(rows),
                          "log_dir": str(root)}))
    else:
        print(table(rows))
        print(f"logs: {root}")
    return 0 if all(r["pass"] for r in rows) else 1


if __name__ == "__main__":
    harness.exit_on_sigterm()
    sys.exit(main())
