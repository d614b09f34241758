"""Faults the harness injects between the processes of a flight, each in a window timed from the
hover phase's start: a UDP relay that can cut or freeze one link (PX4 <-> daemon, or the VIO ->
daemon) or move the VIO's position (a jump, flagged as a reset or not), a TCP relay that freezes
the camera's frames or edits them (a ghost bottle, a rolled frame: frame_edits.py), a sender of
random bytes and a foreign ground station, both aimed at the daemon's link port. Everything here
is real sockets on loopback; the processes under test see only datagrams and frames that stop,
repeat, change, or should not be there.
"""

from __future__ import annotations

import os
import random
import select
import socket
import threading
import time

from pymavlink.dialects.v20 import common as mavlink


class UdpRelay:
    """Side A sends to ``port``; the relay forwards to ``dest_port`` from a socket of its own, and
    what comes back there goes to A's last address. Modes: ``pass``; ``cut`` (both ways dropped);
    ``freeze`` (each new datagram from A is replaced by the last one forwarded: same rate, same
    content, as a VIO whose output stopped changing)."""

    def __init__(self, dest_port: int, listen_port: int = 0, host: str = "127.0.0.1", transform=None):
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind((host, listen_port))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind((host, 0))
        self.dest = (host, dest_port)
        self.front_peer = None
        self.mode = "pass"
        self.last = None
        self.counts = {"forwarded": 0, "returned": 0, "dropped": 0, "repeated": 0}
        # applied to each datagram from A that is forwarded (not to repeats): bytes -> bytes
        self.transform = transform
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.front.getsockname()[1]

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(65536)
                except OSError:
                    continue
                mode = self.mode
                if sock is self.front:
                    self.front_peer = addr
                    if mode == "cut":
                        self.counts["dropped"] += 1
                        continue
                    if mode == "freeze" and self.last is not None:
                        data = self.last
                        self.counts["repeated"] += 1
                    else:
                        if self.transform is not None:
                            data = self.transform(data)
                        self.last = data
                        self.counts["forwarded"] += 1
                    self._send(self.back, data, self.dest)
                else:
                    if mode == "cut":
                        self.counts["dropped"] += 1
                    elif self.front_peer is not None:
                        self.counts["returned"] += 1
                        self._send(self.front, data, self.front_peer)

    @staticmethod
    def _send(sock, data, addr) -> None:
        try:
            sock.sendto(data, addr)
        except OSError:
            pass  # the peer is not listening (yet, or any more): a lost datagram, as UDP has it

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.front.close()
        self.back.close()


class FrameRelay:
    """The camera's AGF1 stream through us: the daemon connects to ``port``, the relay to the frame
    server at ``dest_port``, and forwards whole frames. Mode ``freeze`` sends the last frame again
    in place of each new one (same bytes, same seq and stamp, at the camera's rate: a camera whose
    driver stopped updating); ``edit`` sends each frame through ``edit`` ((header, rgb, depth_mm)
    -> (rgb, depth_mm), frame_edits.py), same seq and stamp; ``pass`` forwards."""

    def __init__(self, dest_port: int, host: str = "127.0.0.1"):
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind((host, 0))
        self.listener.listen(1)
        self.dest = (host, dest_port)
        self.mode = "pass"
        self.edit = None
        self.counts = {"forwarded": 0, "repeated": 0, "edited": 0, "connections": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self.listener.getsockname()[1]

    def _edited(self, frame: bytes) -> bytes:
        from .camera import decode_frame, encode_frame
        header, rgb, depth, _ = decode_frame(frame)
        rgb, depth = self.edit(header, rgb, depth)
        self.counts["edited"] += 1
        return encode_frame(header["seq"], header["stamp_us"], rgb, depth, header)

    def _run(self) -> None:
        from .camera import frame_length
        self.listener.settimeout(0.2)
        while not self._stop.is_set():
            try:
                client, _ = self.listener.accept()
            except OSError:
                continue
            self.counts["connections"] += 1
            try:
                upstream = socket.create_connection(self.dest, timeout=5.0)
            except OSError:
                client.close()
                continue
            upstream.settimeout(0.2)
            buf, last = bytearray(), None
            try:
                while not self._stop.is_set():
                    try:
                        chunk = upstream.recv(1 << 16)
                    except socket.timeout:
                        continue
                    if not chunk:
                        break
                    buf.extend(chunk)
                    while (got := frame_length(buf)) is not None and len(buf) >= got[1]:
                        frame = bytes(buf[:got[1]])
                        del buf[:got[1]]
                        if self.mode == "freeze" and last is not None:
                            frame = last
                            self.counts["repeated"] += 1
                        elif self.mode == "edit" and self.edit is not None:
                            last = frame
                            frame = self._edited(frame)
                        else:
                            last = frame
                            self.counts["forwarded"] += 1
                        client.sendall(frame)
            except (OSError, ValueError):
                pass  # either side went away, or the stream broke: the daemon reconnects
            finally:
                upstream.close()
                client.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.listener.close()


class VioJump:
    """A relay transform for the VIO's ODOMETRY: once ``jump`` is called, every sample's position
    is moved ``jump_m`` along the VIO frame's x (its ENU east) for good, as a VIO that
    relocalized; ``flagged`` says so with reset_counter + 1, otherwise the frames just jump. Any
    datagram that is not one whole ODOMETRY passes unchanged."""

    def __init__(self, jump_m: float, flagged: bool):
        self.jump_m, self.flagged = jump_m, flagged
        self.active = False
        self.changed = 0
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True

    def jump(self) -> None:
        self.active = True

    def __call__(self, data: bytes) -> bytes:
        if not self.active:
            return data
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - not ours to judge: pass it on as it came
            return data
        if len(msgs) != 1 or msgs[0].get_type() != "ODOMETRY":
            return data
        m = msgs[0]
        out = mavlink.MAVLink(None, srcSystem=m.get_srcSystem(), srcComponent=m.get_srcComponent())
        out.seq = m.get_seq()
        reset = (m.reset_counter + 1) & 0xFF if self.flagged else m.reset_counter
        msg = out.odometry_encode(
            m.time_usec, m.frame_id, m.child_frame_id, m.x + self.jump_m, m.y, m.z, list(m.q),
            m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed, list(m.pose_covariance),
            list(m.velocity_covariance), reset, m.estimator_type, m.quality)
        self.changed += 1
        return msg.pack(out)


def jump_window(kind: str, jump: VioJump, after_s: float) -> Window:
    """The jump at ``after_s``; it stays (a relocalized VIO does not jump back)."""
    return Window(kind, after_s, 0.0, jump.jump)


def garbage_datagrams(stop: threading.Event, port: int, rate_hz: float = 200.0, seed: int = 7) -> int:
    """Random datagrams to ``port`` until ``stop``, a third of them starting with a MAVLink 2 magic
    byte and a plausible length, so the scanner has frame starts to reject. Returns the count."""
    rng = random.Random(seed)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    try:
        while not stop.is_set():
            body = bytearray(os.urandom(rng.randint(8, 280)))
            if rng.random() < 1 / 3:
                body[0] = 0xFD
                body[1] = rng.randint(0, 255)
            try:
                sock.sendto(bytes(body), ("127.0.0.1", port))
                sent += 1
            except OSError:
                pass
            time.sleep(1.0 / rate_hz)
    finally:
        sock.close()
    return sent


def foreign_gcs(stop: threading.Event, port: int, autopilot_sysid: int) -> int:
    """A ground station of system 42 at ``port``: heartbeats, a forced disarm of the autopilot and
    position setpoints, well-formed MAVLink 2, until ``stop``. Returns the frames sent."""
    mav = mavlink.MAVLink(None, srcSystem=42, srcComponent=190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0

    def send(msg) -> None:
        nonlocal sent
        try:
            sock.sendto(msg.pack(mav), ("127.0.0.1", port))
            sent += 1
        except OSError:
            pass
    try:
        while not stop.is_set():
            send(mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
            send(mav.command_long_encode(autopilot_sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                         0, 21196, 0, 0, 0, 0, 0))
            for _ in range(10):
                send(mav.set_position_target_local_ned_encode(
                    0, autopilot_sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, 2552, 0, 0, 5.0, 0, 0, 0, 0, 0, 0, 0, 0))
                if stop.wait(0.1):
                    break
    finally:
        sock.close()
    return sent


class Window:
    """One fault window: ``start`` at ``after_s`` past the trigger, ``stop`` ``duration_s`` later.
    Wall times of both ends are kept for the judge."""

    def __init__(self, kind: str, after_s: float, duration_s: float, start, stop=None):
        self.kind, self.after_s, self.duration_s = kind, after_s, duration_s
        self._start, self._stop = start, stop
        self.started_wall = self.stopped_wall = None
        self._timers: list[threading.Timer] = []

    def trigger(self) -> None:
        t_on = threading.Timer(self.after_s, self._on)
        t_on.daemon = True
        self._timers.append(t_on)
        t_on.start()

    def _on(self) -> None:
        self.started_wall = time.time()
        self._start()
        if self._stop is not None:
            t_off = threading.Timer(self.duration_s, self._off)
            t_off.daemon = True
            self._timers.append(t_off)
            t_off.start()

    def _off(self) -> None:
        self.stopped_wall = time.time()
        self._stop()

    def cancel(self) -> None:
        for t in self._timers:
            t.cancel()

    def record(self) -> dict:
        return {"kind": self.kind, "after_hover_s": self.after_s, "duration_s": self.duration_s,
                "started_wall": self.started_wall, "stopped_wall": self.stopped_wall}


def relay_window(kind: str, relay, mode: str, after_s: float, duration_s: float, edit=None) -> Window:
    """A window in which ``relay`` (a UdpRelay or FrameRelay) runs in ``mode``; ``edit`` is the
    FrameRelay's frame edit for mode ``edit``."""
    def on():
        if edit is not None:
            relay.edit = edit
        relay.mode = mode

    def off():
        relay.mode = "pass"
    return Window(kind, after_s, duration_s, on, off)


def ghost_edit(shift_px: int):
    """A FrameRelay edit: the frame's near objects a second time, ``shift_px`` aside."""
    from . import frame_edits
    return lambda header, rgb, depth: frame_edits.ghost(rgb, depth, shift_px)


def roll_edit(roll_deg: float):
    """A FrameRelay edit: the frame turned ``roll_deg`` about its principal point."""
    from . import frame_edits
    return lambda header, rgb, depth: frame_edits.roll(rgb, depth, roll_deg, header["cx"], header["cy"])


def sender_window(kind: str, target, after_s: float, duration_s: float) -> Window:
    """A window that runs ``target(stop_event)`` in a thread while it is open."""
    state = {}

    def on():
        stop = threading.Event()
        th = threading.Thread(target=lambda: state.update(sent=target(stop)), daemon=True)
        state.update(stop=stop, thread=th)
        th.start()

    def off():
        if "stop" in state:
            state["stop"].set()
            state["thread"].join(timeout=3)
    w = Window(kind, after_s, duration_s, on, off)
    w.sent = lambda: state.get("sent")
    return w
