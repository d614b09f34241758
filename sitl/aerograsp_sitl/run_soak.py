"""`sitl/run-soak [--missions N] [--hover-s S] [--log-dir DIR] [--daemon BIN] [--json]`: one
daemon, one real PX4, N hover missions in a row. Each mission is judged (its `mission_end` is a
success, the vehicle ends it on the ground and disarmed by the truth, no crash, tilt within
35°), and after each the daemon's resident memory (VmRSS) and open file descriptors are read
from /proc. The growth is measured from the end of the first mission (allocators and caches
warm up there) to the end of the last. Exit 1 if a mission fails or RSS grew more than
--max-rss-growth-kb (1024) or the fd count grew at all.

This module owns the soak loop and its figures; the processes are harness.py's.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from . import harness, run_scenario

SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "hover.toml"


def proc_figures(pid: int) -> dict:
    status = Path(f"/proc/{pid}/status").read_text()
    rss_kb = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:"))
    fds = len(list(Path(f"/proc/{pid}/fd").iterdir()))
    return {"rss_kb": rss_kb, "fds": fds}


def judge_mission(rc, events, truth_after: list[dict]) -> list[str]:
    problems = run_scenario.mission_problems(rc, run_scenario.last_mission_end(events))
    if not truth_after:
        problems.append("no truth rows for this mission")
        return problems
    if any(r["crashed"] for r in truth_after):
        problems.append("crashed")
    tilt = max(r["tilt_deg"] for r in truth_after)
    if tilt > 35.0:
        problems.append(f"tilted {tilt:.1f}°")
    if not any(not r["on_ground"] for r in truth_after):
        problems.append("never left the ground")
    last = truth_after[-1]
    if not (last["on_ground"] and not last["armed"]):
        problems.append("did not end landed and disarmed")
    return problems


def wait_landed_disarmed(sim, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and sim.alive():
        truth = sim.truth()
        if truth and truth[-1]["on_ground"] and not truth[-1]["armed"]:
            return
        time.sleep(0.5)


def soak(missions: int, hover_s: float, log_dir: Path, daemon_bin, max_rss_growth_kb: int) -> dict:
    vio_port = harness.free_udp_port()
    link_port = harness.free_udp_port()
    rows = []
    with harness.SimProcess(log_dir, str(SCENARIO), mavlink_remote_port=link_port, vio_port=vio_port) as sim:
        overrides = {"mission": {"takeoff_alt_m": 1.5, "hover_s": hover_s}}
        if sim.real_px4:
            link_port = sim.remote_port
            overrides["link"] = {"sysid": sim.sysid, "autopilot_sysid": sim.sysid}
        with harness.DaemonProcess(log_dir, link_port, vio_port, binary=Path(daemon_bin) if daemon_bin else None,
                                   overrides=overrides) as daemon:
            if not daemon.wait_link(20.0):
                raise harness.HarnessError("the daemon did not report its autopilot link within 20 s")
            time.sleep(3.0)  # EKF2 settles on the first VIO samples, as before any flight
            for k in range(missions):
                t0 = time.time()
                rc, events = daemon.mission("hover", timeout_s=60.0 + hover_s)
                wait_landed_disarmed(sim, 20.0)
                truth = [r for r in sim.truth() if r["wall"] >= t0]
                problems = judge_mission(rc, events, truth)
                figures = proc_figures(daemon.proc.pid)
                row = {"mission": k + 1, "ok": not problems, "problems": problems,
                       "wall_s": round(time.time() - t0, 1), **figures}
                rows.append(row)
                print(f"run-soak: mission {k + 1}/{missions}: {'ok' if row['ok'] else 'FAILED'} "
                      f"rss {figures['rss_kb']} kB fds {figures['fds']} ({row['wall_s']} s)"
                      + (f": {'; '.join(problems)}" if problems else ""), file=sys.stderr, flush=True)
                with open(log_dir / "soak.jsonl", "a") as f:
                    f.write(json.dumps(row) + "\n")
                time.sleep(2.0)  # PX4 re-arms only after its land detector has settled
    first, last = rows[0], rows[-1]
    rss_growth = last["rss_kb"] - first["rss_kb"]
    fd_growth = last["fds"] - first["fds"]
    failed = [r["mission"] for r in rows if not r["ok"]]
    ok = not failed and rss_growth <= max_rss_growth_kb and fd_growth <= 0
    return {"ok": ok, "missions": len(rows), "failed": failed, "rss_kb_first": first["rss_kb"],
            "rss_kb_last": last["rss_kb"], "rss_growth_kb": rss_growth, "rss_kb_max": max(r["rss_kb"] for r in rows),
            "fds_first": first["fds"], "fds_last": last["fds"], "fd_growth": fd_growth,
            "realtime_factor": (sim.stats or {}).get("realtime_factor"), "rows": rows, "log_dir": str(log_dir)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="run-soak", description="N hover missions against one daemon and one PX4")
    ap.add_argument("--missions", type=int, default=20)
    ap.add_argument("--hover-s", type=float, default=3.0)
    ap.add_argument("--max-rss-growth-kb", type=int, default=1024)
    ap.add_argument("--log-dir")
    ap.add_argument("--daemon", help="the aerograsp binary (default target/release/aerograsp)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.missions < 2:
        print("run-soak: --missions must be at least 2 (growth is measured between the first and the last)",
              file=sys.stderr)
        return 2
    log_dir = Path(a.log_dir or tempfile.mkdtemp(prefix="aerograsp-soak-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    out = soak(a.missions, a.hover_s, log_dir, a.daemon, a.max_rss_growth_kb)
    if a.json:
        print(json.dumps(out))
    else:
        print(f"{out['missions']} missions, failed: {out['failed'] or 'none'}; RSS {out['rss_kb_first']} -> "
              f"{out['rss_kb_last']} kB (growth {out['rss_growth_kb']} kB, max {out['rss_kb_max']}); fds "
              f"{out['fds_first']} -> {out['fds_last']}; real-time factor {out['realtime_factor']}; logs {log_dir}")
    return 0 if out["ok"] else 1


if __name__ == "__main__":
    harness.exit_on_sigterm()
    sys.exit(main())
