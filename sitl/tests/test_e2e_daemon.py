"""End to end with the release daemon (skipped with the reason when it is not built): the hover
scenario judged by ground truth, the daemon killed mid-hover, and MAVProxy in the middle."""

from __future__ import annotations

from pathlib import Path

import pytest

from aerograsp_sitl import run_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"

pytestmark = [pytest.mark.e2e, pytest.mark.standin_only]


def check_judged(result):
    assert result["judged"], result["reason"]
    assert result["realtime_factor"] is not None and round(result["realtime_factor"], 2) >= 1.0


def test_hover_succeeds_with_small_hover_sigma(daemon_bin, tmp_path):
    r = run_scenario.run(str(SCENARIOS / "hover.toml"), log_dir=str(tmp_path), daemon_bin=str(daemon_bin))
    check_judged(r)
    assert r["outcome"] == "success", f"{r['reason']} (logs: {r['log_dir']})"
    assert all(v <= 5.0 for v in r["hover_std_cm"].values()), r["hover_std_cm"]
    assert not r["crashed"]
    for phase in ("takeoff", "hover", "land"):
        assert phase in r["phases"], f"no {phase} phase in {r['phases']}"


def test_daemon_killed_mid_hover_fails_safe(daemon_bin, tmp_path):
    r = run_scenario.run(str(SCENARIOS / "hover_daemon_kill.toml"), log_dir=str(tmp_path),
                         daemon_bin=str(daemon_bin))
    check_judged(r)
    fs = r["failsafe"]
    assert fs["held"] and fs["hold_s"] >= 3.0, f"no hold after the daemon died: {fs}"
    assert fs["landed_by_autopilot"], f"did not land: {fs}"
    assert fs["max_descent_mps"] < 1.5, f"fell: {fs}"
    assert not r["crashed"]
    assert r["outcome"] == "success", r["reason"]


def test_hover_through_mavproxy(daemon_bin, tmp_path):
    r = run_scenario.run(str(SCENARIOS / "hover.toml"), log_dir=str(tmp_path), daemon_bin=str(daemon_bin),
                         via_mavproxy=True)
    check_judged(r)
    assert r["outcome"] == "success", f"{r['reason']} (logs: {r['log_dir']})"


def test_hover_with_an_autopilot_that_starts_in_mavlink1(daemon_bin, tmp_path):
    """PX4 ≤ v1.16 (MAV_PROTO_VER 0) talks MAVLink 1 until it hears MAVLink 2: a daemon that only
    answered v2 partners would never connect (both sides waiting)."""
    r = run_scenario.run(str(SCENARIOS / "hover_mavlink1.toml"), log_dir=str(tmp_path),
                         daemon_bin=str(daemon_bin))
    check_judged(r)
    assert r["outcome"] == "success", f"{r['reason']} (logs: {r['log_dir']})"
