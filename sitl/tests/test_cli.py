"""The two README commands as a user runs them: `sitl/run-sim` prints its endpoints and stops on
Ctrl-C; `sitl/run-scenario` refuses bad input with a clear message and exit status 2."""

from __future__ import annotations

import json
import signal
import subprocess
import threading
import time
from pathlib import Path

SITL = Path(__file__).resolve().parent.parent


def test_run_sim_prints_endpoints_and_stops_on_ctrl_c():
    proc = subprocess.Popen([str(SITL / "run-sim"), "--no-camera", "--mavlink-listen", "127.0.0.1:0",
                             "--mavlink-remote", "127.0.0.1:9", "--vio", "127.0.0.1:9"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = {}
        t = threading.Thread(target=lambda: line.update(json.loads(proc.stdout.readline() or "{}")), daemon=True)
        t.start()
        t.join(20.0)
        assert line.get("event") == "ready", "no ready line within 20 s"
        assert line["mavlink"]["listen"].startswith("127.0.0.1:") and line["vio"] == "127.0.0.1:9"
        assert "ptys" in line and "camera" in line
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        stopped = json.loads(out.strip().splitlines()[-1])
        assert stopped["event"] == "stopped" and stopped["sim_time_s"] > 0
        assert "MAVLink" in err and "Ctrl-C" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def run_scenario(*args):
    return subprocess.run([str(SITL / "run-scenario"), *args], capture_output=True, text=True, timeout=60)


def test_run_scenario_bad_scenario_names_the_key(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[mission]\nkind = "hover"\nhover_s = -3\n')
    r = run_scenario(str(p))
    assert r.returncode == 2
    assert "mission.hover_s" in r.stderr and "bad.toml" in r.stderr


def test_run_scenario_missing_daemon_is_a_clear_error(tmp_path):
    r = run_scenario(str(SITL / "scenarios" / "hover.toml"), "--daemon", str(tmp_path / "nope"),
                     "--log-dir", str(tmp_path / "logs"))
    assert r.returncode == 2
    assert "not found" in r.stderr and "nope" in r.stderr
