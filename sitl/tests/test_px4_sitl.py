"""Real PX4 SITL firmware in the loop (built by scripts/build-px4): what the simulator, the harness
and the set-up promise about it, against the real binary. A missing build fails these tests (the
README's test command builds it first); nothing here skips.

Measured facts these tests pin (PX4 b67c65bfe6, airframe 22080): PX4 refuses to arm in POSCTL
without RC ("Resolve system health failures first") and arms in OFFBOARD with a live setpoint
stream; its HEARTBEAT says hexarotor (13) / PX4 (12); EKF2_EV_CTRL is an INT32 15; a vision-only
EKF2 gives a local position from the forwarded VIO."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from aerograsp_sitl import harness

REPO = Path(__file__).resolve().parents[2]
SITL = REPO / "sitl"

pytestmark = [pytest.mark.px4]


@pytest.fixture
def px4_sim(px4_bin, tmp_path):
    vio_port = harness.free_udp_port()
    with harness.SimProcess(tmp_path, vio_port=vio_port, autopilot="px4") as sim:
        yield sim


def peer_for(sim) -> harness.MavPeer:
    p = harness.MavPeer(sim.listen, bind_port=sim.remote_port, sysid=sim.sysid)
    p.send(p.mav.heartbeat_encode(18, 8, 0, 0, 4))
    assert p.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1, timeout_s=10.0) is not None, \
        "PX4: no HEARTBEAT on the offboard link within 10 s"
    return p


def read_param(peer, sysid, name, timeout_s=3.0):
    for _ in range(3):
        t0 = peer.mark()
        peer.send(peer.mav.param_request_read_encode(sysid, 1, name.encode(), -1))
        m = peer.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout_s, since=t0)
        if m is not None:
            return m
    return None


def wait_steady_position(peer, tol_m, hold_s, timeout_s):
    """The last LOCAL_POSITION_NED once EKF2's position has stayed within tol_m for hold_s.

    Arming at the first local position is refused now and then (CI, stop 28: TEMPORARILY_REJECTED
    1.5 s after it): EKF2 is still converging on the vision fix. The daemon waits the same way
    before it arms (mission::hover SETTLE_TOL_M / SETTLE_S)."""
    deadline = time.monotonic() + timeout_s
    since, ref, lp = None, None, None
    t0 = peer.mark()
    while time.monotonic() < deadline:
        lp = peer.wait("LOCAL_POSITION_NED", timeout_s=1.0, since=t0)
        if lp is None:
            continue
        t0 = peer.mark()
        p = (lp.x, lp.y, lp.z)
        if ref is None or math.dist(p, ref) > tol_m:
            since, ref = time.monotonic(), p
        elif time.monotonic() - since >= hold_s:
            return lp
    pytest.fail(f"EKF2's local position did not stay within {tol_m} m for {hold_s} s within {timeout_s} s "
                f"(last {lp}); PX4 said {[m.text for m in peer.since(0.0, 'STATUSTEXT')]}")


def test_build_px4_is_skipped_when_nothing_changed(px4_bin):
    r = subprocess.run([str(REPO / "scripts" / "build-px4")], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PATH": f"{REPO / '.venv' / 'bin'}:{os.environ['PATH']}"})
    assert r.returncode == 0, r.stderr
    assert "up to date" in r.stdout, r.stdout


def test_build_px4_refuses_a_tree_that_is_not_px4(tmp_path):
    (tmp_path / "Makefile").write_text("all:\n")
    r = subprocess.run([str(REPO / "scripts" / "build-px4")], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PX4_SRC": str(tmp_path), "PX4_BUILD_ROOT": str(tmp_path / "out")})
    assert r.returncode == 1
    assert "does not look like a PX4-Autopilot tree" in r.stderr and str(tmp_path) in r.stderr


def test_px4_boots_the_airframe_in_lockstep_and_speaks_on_its_ports(px4_sim):
    ready = px4_sim.ready
    assert ready["autopilot"] == "px4" and ready["px4_instance"] >= 0
    peer = peer_for(px4_sim)
    try:
        hb = peer.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1, timeout_s=5.0)
        assert hb.type == mavlink.MAV_TYPE_HEXAROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert hb.get_srcSystem() == ready["sysid"] == ready["px4_instance"] + 1
        ev = read_param(peer, px4_sim.sysid, "EKF2_EV_CTRL")
        assert ev is not None and ev.param_type == mavlink.MAV_PARAM_TYPE_INT32
        # bytewise INT32 in a float field
        import struct
        assert struct.unpack("<i", struct.pack("<f", ev.param_value))[0] == 15
        rotors = read_param(peer, px4_sim.sysid, "CA_ROTOR_COUNT")
        assert rotors is not None and struct.unpack("<i", struct.pack("<f", rotors.param_value))[0] == 6
    finally:
        peer.close()
    # PX4's clock is the simulation's: lockstep answered (almost) every HIL_SENSOR
    log = Path(ready["px4_log"]).read_text()
    assert "Simulator connected on TCP port" in log and "22080" in log


def test_arming_without_rc_is_refused_in_posctl_and_taken_in_offboard(px4_sim):
    peer = peer_for(px4_sim)
    fwd = harness.VioForwarder(peer, px4_sim.vio_port)
    sysid = px4_sim.sysid
    try:
        lp = wait_steady_position(peer, tol_m=0.03, hold_s=2.0, timeout_s=25.0)
        ack = peer.command(176, (1, 3, 0), target=(sysid, 1))  # POSCTL
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        ack = peer.command(400, (1,), target=(sysid, 1))
        assert ack is not None and ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED, ack
        p0 = (lp.x, lp.y, lp.z)
        peer.setpoint = lambda: peer.mav.set_position_target_local_ned_encode(
            0, sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 2552, *p0, 0, 0, 0, 0, 0, 0, 0.0, 0)
        time.sleep(1.5)
        ack = peer.command(176, (1, 6, 0), target=(sysid, 1))  # OFFBOARD
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED
        ack = peer.command(400, (1,), target=(sysid, 1))
        assert ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED, \
            (ack, [m.text for m in peer.since(0.0, "STATUSTEXT")])
        peer.command(400, (0, 21196), target=(sysid, 1))
    finally:
        peer.setpoint = None
        fwd.close()
        peer.close()


def test_mavproxy_attaches_to_the_gcs_link_of_a_running_simulation(px4_sim, tmp_path):
    host, gcs_port = px4_sim.gcs
    out_port = harness.free_udp_port()
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", out_port))
    listener.settimeout(0.5)
    exe = Path(sys.executable).parent / "mavproxy.py"
    state = tmp_path / "mavproxy"
    state.mkdir()
    proc = subprocess.Popen([sys.executable, str(exe), f"--master=udpout:{host}:{gcs_port}",
                             f"--out=udpout:127.0.0.1:{out_port}", "--daemon", "--non-interactive",
                             f"--state-basedir={state}", "--default-modules="],
                            cwd=state, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    try:
        deadline = time.monotonic() + 20.0
        seen = None
        while time.monotonic() < deadline and seen is None:
            try:
                data, _ = listener.recvfrom(65535)
            except socket.timeout:
                continue
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                    seen = m
        assert seen is not None, "MAVProxy relayed no PX4 HEARTBEAT from the GCS link within 20 s"
        assert seen.get_srcSystem() == px4_sim.sysid
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        listener.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead for us
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_px4_dying_ends_the_run_with_the_reason(px4_sim):
    pid = px4_sim.ready["px4_pid"]
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 15.0
    while px4_sim.alive() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not px4_sim.alive(), "the simulator kept running after PX4 died"
    px4_sim.__exit__(None, None, None)
    assert px4_sim.stats is not None and "PX4 exited" in (px4_sim.stats.get("end_reason") or ""), px4_sim.stats


def test_a_px4_power_cut_in_the_scenario_reboots_it_and_lockstep_resumes(px4_bin, tmp_path):
    """[faults] px4_restarts: PX4 is killed at 4 s of simulation, the world runs on without it and
    PX4 boots again 11 s later (longer than the simulator's 10 s lockstep stall limit, which
    must not count the time PX4 is off); its heartbeat comes back on the same link and the
    simulator records the cut, the restart and the new connection (before: PX4 dying always
    ended the run)."""
    scen = tmp_path / "restart.toml"
    scen.write_text((SITL / "scenarios" / "hover.toml").read_text() + "\n[faults]\npx4_restarts = [[4.0, 11.0]]\n")
    with harness.SimProcess(tmp_path, str(scen), vio_port=harness.free_udp_port()) as sim:
        first_pid = sim.ready["px4_pid"]
        peer = peer_for(sim)
        try:
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline and sim.alive():
                truth = sim.truth()
                if truth and truth[-1]["t"] >= 19.0:
                    break
                time.sleep(0.2)
            assert sim.alive(), "the simulator ended at PX4's power cut"
            t0 = peer.mark()
            hb = peer.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1, timeout_s=30.0, since=t0)
            assert hb is not None, "no HEARTBEAT from the rebooted PX4"
            out = subprocess.run(["pgrep", "-f", f"px4 -d -i {sim.ready['px4_instance']} "],
                                 capture_output=True, text=True).stdout.split()
            assert out and str(first_pid) not in out, f"PX4's processes: {out} (first {first_pid})"
        finally:
            peer.close()
    stats = sim.stats or {}
    assert not stats.get("end_reason"), stats
    (r,) = stats["px4_restarts"]
    assert 4.0 <= r["at_s"] < 4.1 and r["down_s"] == 11.0 and not r["armed_at_cut"], r
    assert 15.0 <= r["started_s"] < 15.1 and r["connected_s"] >= r["started_s"], r
    # lockstep again: the rebooted PX4 answers (nearly) every HIL_SENSOR at 250 Hz (the first
    # version read nothing after PX4's first answer and stalled)
    run_s = stats["sim_time_s"] - r["connected_s"]
    assert run_s > 2.0 and r["answers_since"] >= 0.8 * 250 * run_s, (run_s, r)
    log = Path(sim.ready["px4_log"]).read_text()
    assert log.count("Simulator connected on TCP port") == 2, log[-2000:]


def test_no_px4_is_left_running_when_the_simulator_is_killed(px4_bin, tmp_path):
    sim = harness.SimProcess(tmp_path, autopilot="px4")
    sim.__enter__()
    pid = sim.ready["px4_pid"]
    assert _alive(pid)
    sim.proc.kill()  # SIGKILL: no teardown code runs
    sim.proc.wait(10)
    deadline = time.monotonic() + 10.0
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    sim.__exit__(None, None, None)
    assert not _alive(pid), f"PX4 (pid {pid}) outlived its simulator"


def test_px4_that_never_connects_names_the_port(tmp_path):
    (tmp_path / "bin").mkdir()
    fake = tmp_path / "bin" / "px4"
    fake.write_text("#!/bin/sh\nsleep 60\n")
    fake.chmod(0o755)
    etc = tmp_path / "etc" / "init.d-posix" / "airframes"
    etc.mkdir(parents=True)
    (tmp_path / "etc" / "init.d-posix" / "rcS").write_text("")
    (etc / "22080_aerograsp_hexa_x").write_text("")
    env = {**os.environ, "AEROGRASP_PX4_BIN": str(fake), "AEROGRASP_PX4_CONNECT_TIMEOUT_S": "3",
           "PYTHONPATH": str(SITL), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    r = subprocess.run([sys.executable, "-m", "aerograsp_sitl.sim", "--no-camera", "--log-dir", str(tmp_path / "logs")],
                       capture_output=True, text=True, timeout=60, env=env, cwd=SITL)
    assert r.returncode == 2
    assert "did not connect to tcp 127.0.0.1:456" in r.stderr and "waited for the TCP connection" in r.stderr, r.stderr


def test_unknown_scenario_key_is_refused_before_px4_starts(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[mission]\nkind = "hover"\n[vio]\nlatency = 80\n')
    r = subprocess.run([str(SITL / "run-scenario"), str(p)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "vio.latency" in r.stderr and "bad.toml" in r.stderr
