"""Process harness for tests and `run-scenario`: the simulator, the daemon, MAVProxy, and a pymavlink
peer that plays the companion computer.

Every process is a context manager with a readiness deadline and a sure teardown (SIGINT/SIGTERM,
then SIGKILL), logs under a directory the caller owns, and ports chosen free by the OS, so runs can
go side by side. The peer (`MavPeer`) is a real UDP endpoint with pymavlink's codec; it can answer
TIMESYNC like the daemon does and forward the simulator's VIO to the autopilot as ODOMETRY, so the
conformance tests drive the autopilot the way the daemon would, and run unchanged against a real
PX4 SITL (`--autopilot udp:HOST:PORT`).
"""

from __future__ import annotations

import ctypes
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

from pymavlink.dialects.v20 import common as mavlink

SITL_DIR = Path(__file__).resolve().parent.parent
REPO_DIR = SITL_DIR.parent
DEFAULT_DAEMON = REPO_DIR / "target" / "release" / "aerograsp"
DEFAULT_CONFIG = REPO_DIR / "config.toml"


class HarnessError(RuntimeError):
    pass


_PR_SET_PDEATHSIG = 1
try:
    # loaded here, not in the child: between fork and exec only the call itself is safe
    _LIBC = ctypes.CDLL("libc.so.6", use_errno=True)
except OSError:
    _LIBC = None


def _die_with_parent() -> None:
    """preexec_fn: SIGTERM when the harness dies, however it dies (SIGKILL, a crash): the
    daemon then commands its safe state and exits, the simulator exits and takes its PX4
    with it (px4_sitl.py). Without it a killed batch left its daemon running."""
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def spawn(cmd, **kwargs) -> subprocess.Popen:
    """subprocess.Popen for every process the harness starts (see _die_with_parent). Start them
    from the main thread: the death signal follows the thread that forked, not the process."""
    return subprocess.Popen(cmd, preexec_fn=_die_with_parent, **kwargs)


def exit_on_sigterm() -> None:
    """SIGTERM as SystemExit in the main thread, so every context manager's teardown runs (a
    plain SIGTERM ends Python without them)."""
    def _exit(signum, _frame):
        raise SystemExit(128 + signum)
    signal.signal(signal.SIGTERM, _exit)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _terminate(proc: subprocess.Popen, sig=signal.SIGTERM, grace_s: float = 5.0) -> None:
    if proc.poll() is not None:
        return
    try:
        proc.send_signal(sig)
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5.0)
    except ProcessLookupError:
        pass


# ---------------------------------------------------------------------------------------------
class SimProcess:
    """`python -m aerograsp_sitl.sim` with its endpoints read from the ready line.

    With ``autopilot="px4"`` (the scenario's default) the simulator starts real PX4 SITL (instance
    N chosen free, PX4's working directory and ULog under ``log_dir/px4``); PX4 then sends to the
    daemon's port 14540+N and ``mavlink_remote_port`` is ignored: read ``remote_port`` and ``sysid``
    from the ready line instead."""

    def __init__(self, log_dir, scenario: str | None = None, mavlink_remote_port: int | None = None,
                 vio_port: int | None = None, camera: bool = False, truth_log: bool = True,
                 ready_timeout_s: float = 90.0, extra_args: list | None = None, autopilot: str | None = None):
        self.log_dir = Path(log_dir)
        self.scenario = scenario
        self.autopilot = autopilot
        self.mavlink_remote_port = mavlink_remote_port or free_udp_port()
        self.vio_port = vio_port or free_udp_port()
        self.camera = camera
        self.truth_log_path = self.log_dir / "truth.jsonl" if truth_log else None
        self.ready_timeout_s = ready_timeout_s
        self.extra_args = list(extra_args or [])
        self.proc: subprocess.Popen | None = None
        self.ready: dict | None = None
        self.stats: dict | None = None
        self.wall_start: float | None = None

    def command(self) -> list:
        override = os.environ.get("AEROGRASP_SIM_CMD")  # e.g. a profiling wrapper
        cmd = override.split() if override else [sys.executable, "-m", "aerograsp_sitl.sim"]
        if self.scenario:
            cmd.append(str(Path(self.scenario).resolve()))
        cmd += ["--mavlink-listen", "127.0.0.1:0", "--mavlink-remote", f"127.0.0.1:{self.mavlink_remote_port}",
                "--vio", f"127.0.0.1:{self.vio_port}", "--log-dir", str(self.log_dir)]
        if self.autopilot:
            cmd += ["--autopilot", self.autopilot]
        cmd += ["--camera-port", "0"] if self.camera else ["--no-camera"]
        if self.truth_log_path:
            cmd += ["--truth-log", str(self.truth_log_path)]
        return cmd + self.extra_args

    def __enter__(self) -> "SimProcess":
        self.log_dir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env["PYTHONPATH"] = str(SITL_DIR) + os.pathsep + env.get("PYTHONPATH", "")
        env.setdefault("MUJOCO_GL", "egl")
        self._stderr = open(self.log_dir / "sim.stderr.log", "w")
        self.proc = spawn(self.command(), stdout=subprocess.PIPE, stderr=self._stderr, env=env,
                          cwd=str(SITL_DIR), text=True)
        self.wall_start = time.time()
        ready = {}
        done = threading.Event()

        def read_ready():
            line = self.proc.stdout.readline()
            if line:
                try:
                    ready.update(json.loads(line))
                except json.JSONDecodeError:
                    ready["bad"] = line
            done.set()

        threading.Thread(target=read_ready, daemon=True).start()
        if not done.wait(self.ready_timeout_s) or ready.get("event") != "ready":
            self.__exit__(None, None, None)
            why = ready.get("reason") if ready.get("event") == "failed" else None
            if not why:
                # what the simulator said before it gave up (e.g. no PX4 build)
                try:
                    tail = (self.log_dir / "sim.stderr.log").read_text(errors="replace").strip().splitlines()[-3:]
                except OSError:
                    tail = []
                why = "; ".join(tail) or None
            raise HarnessError(f"sim: {why}" if why else
                               f"sim: no ready line within {self.ready_timeout_s} s "
                               f"(got {ready!r}; see {self.log_dir / 'sim.stderr.log'})")
        self.ready = ready
        return self

    @property
    def listen(self) -> tuple[str, int]:
        host, port = self.ready["mavlink"]["listen"].rsplit(":", 1)
        return host, int(port)

    @property
    def remote_port(self) -> int:
        """The UDP port the autopilot sends its offboard stream to (the daemon binds it)."""
        return int(self.ready["mavlink"]["remote"].rsplit(":", 1)[1])

    @property
    def sysid(self) -> int:
        return int(self.ready.get("sysid", 1))

    @property
    def ptys(self) -> dict:
        """The arm's device ptys ({"servo_bus": path, "gy53": path}; {} with the arm disabled)."""
        return dict(self.ready.get("ptys") or {}) if self.ready else {}

    @property
    def real_px4(self) -> bool:
        return self.ready is not None and self.ready.get("autopilot") == "px4"

    @property
    def gcs(self) -> tuple[str, int] | None:
        g = self.ready.get("gcs") if self.ready else None
        if not g:
            return None
        host, port = g.rsplit(":", 1)
        return host, int(port)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def __exit__(self, *exc) -> None:
        if self.proc is None:
            return
        _terminate(self.proc, signal.SIGINT, grace_s=10.0)
        try:
            rest = self.proc.stdout.read() if self.proc.stdout else ""
        except (OSError, ValueError):
            rest = ""
        for line in rest.splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get("event") == "stopped":
                self.stats = rec
        self._stderr.close()

    def truth(self) -> list[dict]:
        if not self.truth_log_path or not self.truth_log_path.exists():
            return []
        out = []
        for line in self.truth_log_path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass  # a line cut by the stop
        return out


# ---------------------------------------------------------------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise HarnessError(f"config: cannot write value {v!r}")


def dump_toml(data: dict) -> str:
    """A small TOML writer for the daemon config (tables of scalars, nested tables)."""
    lines = []

    def table(prefix: str, d: dict):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        lines.append("")
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(lines)


def pty_overrides(base: dict, ptys: dict | None) -> dict:
    """The daemon config overrides that point its ``[arm]`` at the simulator's ptys: ``arm.bus_port``
    (the servo bus) and ``arm.gy53_port``. Only when the base config has an ``[arm]`` table: a
    daemon without one would refuse an unknown section."""
    if not ptys or not isinstance(base.get("arm"), dict):
        return {}
    arm = {}
    if ptys.get("servo_bus"):
        arm["bus_port"] = ptys["servo_bus"]
    if ptys.get("gy53"):
        arm["gy53_port"] = ptys["gy53"]
    return {"arm": arm} if arm else {}


def daemon_config(base_path: Path, link_port: int, vio_port: int, socket_path: Path, overrides: dict | None = None,
                  ptys: dict | None = None) -> str:
    """The daemon's config for a run: the base file, the harness's ports, the simulator's ptys
    (``pty_overrides``), then the scenario's overrides."""
    import tomllib

    data = tomllib.loads(Path(base_path).read_text())
    data.setdefault("link", {})["address"] = f"udpin:127.0.0.1:{link_port}"
    data.setdefault("vio", {})["address"] = f"udpin:127.0.0.1:{vio_port}"
    data.setdefault("control", {})["socket_path"] = str(socket_path)
    for overlay in (pty_overrides(data, ptys), overrides or {}):
        for section, values in overlay.items():
            data.setdefault(section, {}).update(values)
    return dump_toml(data)


def control_request(socket_path, request: dict, timeout_s: float = 3.0) -> dict:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(socket_path))
        s.sendall((json.dumps(request) + "\n").encode())
        buf = b""
        while b"\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    line = buf.split(b"\n", 1)[0]
    if not line:
        raise HarnessError(f"control socket {socket_path}: empty reply to {request.get('cmd')}")
    return json.loads(line)


class DaemonProcess:
    """`aerograsp run --config TEMP` on chosen ports; ready when its control socket answers."""

    def __init__(self, log_dir, link_port: int, vio_port: int, binary: Path | None = None,
                 base_config: Path = DEFAULT_CONFIG, overrides: dict | None = None, ready_timeout_s: float = 20.0,
                 ptys: dict | None = None):
        self.log_dir = Path(log_dir)
        self.binary = Path(binary or os.environ.get("AEROGRASP_BIN", DEFAULT_DAEMON))
        self.link_port, self.vio_port = link_port, vio_port
        self.socket_path = self.log_dir / "control.sock"
        self.config_path = self.log_dir / "aerograsp.toml"
        self.base_config = base_config
        self.overrides = overrides
        self.ptys = ptys  # the simulator's ready-line "ptys": {"servo_bus": path, "gy53": path}
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen | None = None

    def __enter__(self) -> "DaemonProcess":
        if not self.binary.exists():
            raise HarnessError(f"daemon: binary {self.binary} not found (cargo build --release)")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.config_path.write_text(daemon_config(self.base_config, self.link_port, self.vio_port,
                                                  self.socket_path, self.overrides, self.ptys))
        self._log = open(self.log_dir / "daemon.log", "w")
        env = dict(os.environ)
        env.setdefault("RUST_LOG", "info")
        self.proc = spawn([str(self.binary), "run", "--config", str(self.config_path)],
                          stdout=self._log, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + self.ready_timeout_s
        last_err = "socket not there yet"
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self.__exit__(None, None, None)
                raise HarnessError(f"daemon: exited with {self.proc.returncode} during start "
                                   f"(see {self.log_dir / 'daemon.log'})")
            if self.socket_path.exists():
                try:
                    control_request(self.socket_path, {"cmd": "status"}, 1.0)
                    return self
                except (OSError, ValueError, HarnessError) as e:
                    last_err = str(e)
            time.sleep(0.1)
        self.__exit__(None, None, None)
        raise HarnessError(f"daemon: control socket not answering within {self.ready_timeout_s} s ({last_err})")

    def status(self) -> dict:
        return control_request(self.socket_path, {"cmd": "status"})

    def wait_link(self, timeout_s: float = 15.0) -> bool:
        """Until the daemon reports its autopilot link connected (status link.connected)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                st = self.status()
            except (OSError, ValueError, HarnessError):
                st = {}
            link = st.get("link") if isinstance(st, dict) else None
            if isinstance(link, dict) and link.get("connected") is True:
                return True
            if self.proc is not None and self.proc.poll() is not None:
                return False
            time.sleep(0.2)
        return False

    def kill(self) -> None:
        """SIGKILL: the daemon dies without a word, as in a crash."""
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)

    def mission(self, kind: str, on_event=None, timeout_s: float = 120.0) -> tuple[int | None, list[dict]]:
        """`aerograsp mission start --kind KIND --watch`; (exit code or None on timeout, events)."""
        cmd = [str(self.binary), "mission", "start", "--kind", kind, "--watch", "--socket", str(self.socket_path),
               "--json"]
        events = []
        with open(self.log_dir / "mission.log", "w") as log:
            proc = spawn(cmd, stdout=subprocess.PIPE, stderr=log, text=True)
            timer = threading.Timer(timeout_s, proc.kill)
            timer.start()
            try:
                for line in proc.stdout:
                    log.write(line)
                    try:
                        ev = json.loads(line)
                    except json.JSONDecodeError:
                        continue
                    ev["_wall"] = time.time()
                    events.append(ev)
                    if on_event:
                        on_event(ev)
                rc = proc.wait(timeout=10)
            finally:
                timed_out = not timer.is_alive() and proc.returncode is not None and proc.returncode < 0
                timer.cancel()
                _terminate(proc)
        return (None if timed_out else rc), events

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            _terminate(self.proc, signal.SIGTERM, grace_s=10.0)
            self._log.close()


class MavproxyProcess:
    """MAVProxy as the ground station routing between the autopilot and the daemon."""

    def __init__(self, log_dir, master_port: int, out_port: int, ready_timeout_s: float = 20.0):
        self.log_dir = Path(log_dir)
        self.master_port, self.out_port = master_port, out_port
        self.ready_timeout_s = ready_timeout_s
        self.proc = None

    def __enter__(self) -> "MavproxyProcess":
        exe = Path(sys.executable).parent / "mavproxy.py"
        if not exe.exists():
            raise HarnessError(f"mavproxy: {exe} not found (pip install mavproxy)")
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_dir / "mavproxy.log", "w")
        state = self.log_dir / "mavproxy-state"
        state.mkdir(exist_ok=True)
        cmd = [sys.executable, str(exe), f"--master=udpin:127.0.0.1:{self.master_port}",
               f"--out=udpout:127.0.0.1:{self.out_port}", "--daemon", "--non-interactive",
               f"--state-basedir={state}", "--default-modules=", "--streamrate=-1", "--source-system=255"]
        self.proc = spawn(cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                          cwd=str(state))
        time.sleep(1.0)
        if self.proc.poll() is not None:
            self.__exit__(None, None, None)
            raise HarnessError(f"mavproxy: exited with {self.proc.returncode} (see {self.log_dir / 'mavproxy.log'})")
        return self

    def __exit__(self, *exc) -> None:
        if self.proc is not None:
            _terminate(self.proc, signal.SIGTERM, grace_s=5.0)
            self._log.close()


# ---------------------------------------------------------------------------------------------
class MavPeer:
    """A pymavlink UDP peer of the autopilot (the companion computer's side of the link)."""

    def __init__(self, autopilot: tuple[str, int], bind_port: int = 0, sysid: int = 1, compid: int = 191,
                 answer_timesync: bool = True, heartbeat: bool = True,
                 mav_type: int = mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
        self.autopilot = autopilot
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1" if autopilot[0] in ("127.0.0.1", "localhost") else "0.0.0.0", bind_port))
        self.sock.settimeout(0.1)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.answer_timesync = answer_timesync
        self.mav_type = mav_type
        self.lock = threading.Lock()
        self.msgs: list[tuple[float, object, bytes]] = []  # (arrival monotonic, msg, first byte)
        self.raw_first_bytes: list[int] = []
        self.stop = threading.Event()
        self.t0 = time.monotonic()
        self.setpoint = None  # a callable returning a message to stream at 20 Hz, or None
        self.ev_forward = None
        self._threads = [threading.Thread(target=self._rx, daemon=True)]
        if heartbeat:
            self._threads.append(threading.Thread(target=self._tx, daemon=True))
        for t in self._threads:
            t.start()

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def now_us(self) -> int:
        return int((time.monotonic() - self.t0) * 1e6)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.autopilot)

    def _rx(self):
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            now = time.monotonic()
            try:
                msgs = self.mav.parse_buffer(data) or []
            except mavlink.MAVError:
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    continue
                if m.get_type() == "TIMESYNC" and m.tc1 == 0 and self.answer_timesync:
                    self.send(self.mav.timesync_encode(self.now_us() * 1000, m.ts1))
                with self.lock:
                    self.msgs.append((now, m, data[0]))
                    if len(self.msgs) > 200000:
                        del self.msgs[:100000]

    def _tx(self):
        next_hb = 0.0
        while not self.stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                try:
                    self.send(self.mav.heartbeat_encode(self.mav_type,
                                                        mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))
                except OSError:
                    return
            sp = self.setpoint
            if sp is not None:
                try:
                    self.send(sp())
                except OSError:
                    return
            time.sleep(0.05)

    # ---- queries ------------------------------------------------------------------------------
    def mark(self) -> float:
        return time.monotonic()

    def since(self, t0: float, mtype: str | None = None) -> list:
        with self.lock:
            return [m for (t, m, _) in self.msgs if t >= t0 and (mtype is None or m.get_type() == mtype)]

    def wait(self, mtype: str, pred=None, timeout_s: float = 3.0, since: float | None = None):
        """The first message of the type (after `since`) that satisfies pred, or None."""
        start = since if since is not None else time.monotonic()
        deadline = time.monotonic() + timeout_s
        seen = 0
        while True:
            with self.lock:
                cand = [m for (t, m, _) in self.msgs if t >= start and m.get_type() == mtype]
            for m in cand[seen:]:
                if pred is None or pred(m):
                    return m
            seen = len(cand)
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.02)

    def rate_hz(self, mtype: str, duration_s: float) -> float:
        t0 = time.monotonic()
        time.sleep(duration_s)
        return len(self.since(t0, mtype)) / duration_s

    def command(self, command: int, params=(0, 0, 0, 0, 0, 0, 0), target=(1, 1), timeout_s: float = 2.0,
                attempts: int = 2):
        """COMMAND_LONG and its ACK (None if no ACK came)."""
        p = list(params) + [0] * (7 - len(params))
        for attempt in range(attempts):
            t0 = time.monotonic()
            self.send(self.mav.command_long_encode(target[0], target[1], command, attempt, *p))
            ack = self.wait("COMMAND_ACK", lambda m: m.command == command, timeout_s, since=t0)
            if ack is not None:
                return ack
        return None

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self.sock.close()


class GcsMonitor:
    """A ground station on real PX4's GCS link (UDP 18570+N): what PX4 says it does, for the judge.

    It records PX4's HEARTBEAT (mode, armed), LOCAL_POSITION_NED (EKF2's estimate; its
    ``time_boot_ms`` is PX4's clock, which in lockstep *is* the simulation's) and STATUSTEXT."""

    def __init__(self, gcs: tuple[str, int], sysid: int = 1):
        self.sysid = sysid
        self.peer = MavPeer(gcs, sysid=255, compid=190, answer_timesync=False,
                            mav_type=mavlink.MAV_TYPE_GCS)

    def heartbeats(self) -> list[dict]:
        """[{wall, main, sub, armed}] of PX4's own heartbeats."""
        with self.peer.lock:
            rows = [(t, m) for (t, m, _) in self.peer.msgs if m.get_type() == "HEARTBEAT"
                    and m.get_srcSystem() == self.sysid and m.get_srcComponent() == 1]
        off = time.time() - time.monotonic()
        return [{"wall": t + off, "main": (m.custom_mode >> 16) & 0xFF, "sub": (m.custom_mode >> 24) & 0xFF,
                 "armed": bool(m.base_mode & 128)} for t, m in rows]

    def local_positions(self) -> list[dict]:
        """[{t (PX4 = sim seconds), p [x, y, z]}] of EKF2's local position."""
        out = []
        for m in self.peer.since(0.0, "LOCAL_POSITION_NED"):
            out.append({"t": m.time_boot_ms / 1000.0, "p": [m.x, m.y, m.z], "v": [m.vx, m.vy, m.vz]})
        return out

    def statustexts(self) -> list[str]:
        return [m.text for m in self.peer.since(0.0, "STATUSTEXT")]

    def close(self) -> None:
        self.peer.close()


def _q_converter():
    from .world import q_flu_enu_to_frd_ned  # the one ENU/NED conversion place

    return q_flu_enu_to_frd_ned


class VioForwarder:
    """Receives the simulator's VIO (ODOMETRY, ENU) and forwards it to the autopilot as NED
    ODOMETRY (estimator_type VIO), as the daemon does; the conformance tests' stand-in for it."""

    def __init__(self, peer: MavPeer, port: int):
        self.peer = peer
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=197)
        self.enabled = threading.Event()
        self.enabled.set()
        self.forwarded = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        q_flu_enu_to_frd_ned = _q_converter()

        while not self.stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            try:
                msgs = self.mav.parse_buffer(data) or []
            except mavlink.MAVError:
                continue
            for m in msgs:
                if m.get_type() != "ODOMETRY" or not self.enabled.is_set():
                    continue
                q = [float(x) for x in q_flu_enu_to_frd_ned(list(m.q))]
                cov = list(m.pose_covariance)
                pose_cov = [math.nan] * 21
                pose_cov[0], pose_cov[6], pose_cov[11] = cov[6], cov[0], cov[11]
                out = self.peer.mav.odometry_encode(
                    m.time_usec, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, m.y, m.x, -m.z,
                    q, m.vy, m.vx, -m.vz, math.nan, math.nan, math.nan,
                    pose_cov, [math.nan] * 21, m.reset_counter, mavlink.MAV_ESTIMATOR_TYPE_VIO, m.quality)
                try:
                    self.peer.send(out)
                    self.forwarded += 1
                except OSError:
                    return

    def close(self):
        self.stop.set()
        self.thread.join(timeout=1.0)
        self.sock.close()
