"""Real PX4 SITL firmware as a child process: which binary, which instance, its ports, its logs.

PX4 is built by ``scripts/build-px4`` into ``.px4/`` (the airframe is
``sitl/px4/airframes/22080_aerograsp_hexa_x``). One instance N owns, by PX4's own port scheme
(``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink``, ``px4-rc.mavlinksim``): the simulator TCP
port 4560+N (we listen, PX4 connects), the offboard link UDP 14580+N → 14540+N (the daemon's),
the GCS link UDP 18570+N (QGroundControl or MAVProxy attach with ``udpout:127.0.0.1:18570+N``),
the payload 14280+N and gimbal 13030+N links, and MAV_SYS_ID N+1. ``pick_instance`` takes the
lowest N whose ports are free and holds a lock file for it, so parallel runs never share one.

Teardown is sure: PX4 runs in its own process group with PR_SET_PDEATHSIG, so it dies with the
simulator even when the simulator is SIGKILLed; ``stop()`` sends SIGTERM, then SIGKILL to the group.
Each run gets a fresh working directory (parameters, ``log/`` with the ULog) under the run's log
directory; nothing is shared between runs.
"""

from __future__ import annotations

import ctypes
import fcntl
import os
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parents[2]
AIRFRAME_ID = 22080
BUILD_LABEL = "aerograsp"
MAX_INSTANCE = 9  # PX4 maps the offboard remote port of instances > 9 onto one port (14549)
_PR_SET_PDEATHSIG = 1


class Px4Error(RuntimeError):
    pass


def build_dir() -> Path:
    root = os.environ.get("PX4_BUILD_ROOT")
    base = Path(root) if root else REPO / ".px4"
    return base / "src" / "build" / f"px4_sitl_{BUILD_LABEL}"


def px4_binary() -> Path:
    """The PX4 binary: $AEROGRASP_PX4_BIN, else the one scripts/build-px4 made; Px4Error if none."""
    env = os.environ.get("AEROGRASP_PX4_BIN")
    path = Path(env) if env else build_dir() / "bin" / "px4"
    if not path.is_file() or not os.access(path, os.X_OK):
        raise Px4Error(f"px4: no PX4 SITL binary at {path}; build it with scripts/build-px4 "
                       f"(scripts/setup does)")
    return path


def ports(instance: int) -> dict:
    n = int(instance)
    return {"simulator_tcp": 4560 + n, "offboard_local_udp": 14580 + n, "offboard_remote_udp": 14540 + n,
            "gcs_udp": 18570 + n, "payload_udp": 14280 + n, "gimbal_udp": 13030 + n}


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("0.0.0.0", port))
            return True
        except OSError:
            return False


def _tcp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


class InstanceLock:
    """An instance number held for the life of this object (a lock file in /tmp)."""

    def __init__(self, instance: int, fd: int, path: str):
        self.instance, self._fd, self.path = instance, fd, path

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def pick_instance(preferred: Optional[int] = None) -> InstanceLock:
    """Lock the lowest instance 0..9 (or ``preferred``) whose ports are all free."""
    candidates = [preferred] if preferred is not None else list(range(MAX_INSTANCE + 1))
    busy = []
    for n in candidates:
        path = f"/tmp/aerograsp-px4-instance-{n}.lock"
        fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            busy.append(f"{n} (locked by another run)")
            continue
        p = ports(n)
        taken = [f"tcp {p['simulator_tcp']}"] if not _tcp_free(p["simulator_tcp"]) else []
        taken += [f"udp {p[k]}" for k in ("offboard_local_udp", "offboard_remote_udp", "gcs_udp",
                                           "payload_udp", "gimbal_udp") if not _udp_free(p[k])]
        if taken:
            os.close(fd)
            busy.append(f"{n} ({', '.join(taken)} in use)")
            continue
        return InstanceLock(n, fd, path)
    raise Px4Error("px4: no free PX4 SITL instance: " + "; ".join(busy))


def _child_setup() -> None:
    os.setpgrp()
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except OSError:
        pass


class Px4Process:
    """One PX4 SITL instance (``px4 -d -i N -w WORKDIR ETC``) with the aerograsp airframe."""

    def __init__(self, instance: int, work_dir, params: Optional[dict] = None,
                 binary: Optional[Path] = None):
        self.instance = int(instance)
        self.work_dir = Path(work_dir)
        self.params = dict(params or {})
        self.binary = Path(binary) if binary else px4_binary()
        self.etc_dir = self.binary.parent.parent / "etc"
        if not (self.etc_dir / "init.d-posix" / "rcS").is_file():
            raise Px4Error(f"px4: {self.etc_dir} has no init.d-posix/rcS (an incomplete PX4 build?)")
        airframe = self.etc_dir / "init.d-posix" / "airframes" / f"{AIRFRAME_ID}_aerograsp_hexa_x"
        if not airframe.is_file():
            raise Px4Error(f"px4: the build at {self.etc_dir} lacks the airframe {airframe.name}; "
                           f"rebuild with scripts/build-px4")
        self.log_path = self.work_dir / "px4.log"
        self.proc: Optional[subprocess.Popen] = None
        self.started_wall: Optional[float] = None

    def env(self) -> dict:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PX4_")}
        # no PX4_SIM_HOSTNAME / PX4_SIM_HOST_ADDR: simulator_mavlink connects to localhost:4560+N;
        # no CI: PX4's scripts change behaviour under CI=true
        env.update({"PX4_SYS_AUTOSTART": str(AIRFRAME_ID), "PX4_SIM_MODEL": "aerograsp_hexa_x"})
        env.pop("CI", None)
        for name, value in self.params.items():
            env[f"PX4_PARAM_{name}"] = _param_text(value)
        return env

    def start(self) -> "Px4Process":
        self.work_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_path, "ab")
        cmd = [str(self.binary), "-d", "-i", str(self.instance), "-w", str(self.work_dir), str(self.etc_dir)]
        try:
            self.proc = subprocess.Popen(cmd, cwd=self.work_dir, env=self.env(), stdin=subprocess.DEVNULL,
                                         stdout=log, stderr=subprocess.STDOUT, preexec_fn=_child_setup)
        except OSError as e:
            raise Px4Error(f"px4: cannot start {self.binary}: {e}") from e
        finally:
            log.close()
        self.started_wall = time.monotonic()
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def returncode(self) -> Optional[int]:
        return None if self.proc is None else self.proc.poll()

    def log_tail(self, lines: int = 12) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def ulog(self) -> Optional[Path]:
        """The newest ULog this instance wrote (PX4 logs from boot until disarm: SDLOG_MODE 1)."""
        logs = sorted((self.work_dir / "log").glob("**/*.ulg"), key=lambda p: p.stat().st_mtime)
        return logs[-1] if logs else None

    def kill(self) -> Optional[int]:
        """Power cut: SIGKILL to PX4's process group, no shutdown of its own."""
        return self.stop(grace_s=0.0)

    def stop(self, grace_s: float = 5.0) -> Optional[int]:
        if self.proc is None:
            return None
        if self.proc.poll() is None and grace_s > 0:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                pass
        # the group too: PX4 may leave helper processes (px4-* clients) behind
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            return self.proc.wait(2.0)
        except subprocess.TimeoutExpired:
            return None


def _param_text(value) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    raise Px4Error(f"px4: parameter value {value!r} is not a number")
