"""GY-53 (VL53L0X with its own MCU) emulator: the DCS slider's time-of-flight sensor on a pty.

Owns the module's UART behaviour (shared/reference/devices.md §3, from the vendor manual) and the
geometry that turns the simulated slider into a distance, so the daemon's GY-53 parser and its
slider feedback run against the bytes a real module sends.

* Output: 8-byte frames ``5A 5A 15 03 DH DL MODE SUM`` — distance in mm big-endian, SUM = low byte
  of the plain sum of bytes 0..6 — continuously at the mode's period, or one per query.
* Modes (MODE byte; period; noise σ): 0 long range 35 ms 20 mm; 1 fast 22 ms 15 mm; 2 high
  precision (power-on default) 200 ms 5 mm; 3 general 35 ms 10 mm. **Assumption:** σ is half the
  vendor's ± figure (±4/±3/±1/±2 cm), i.e. the vendor's band read as about 2σ; no ST accuracy
  table was checked.
* Host commands ``A5 cmd sum`` (sum = (0xA5 + cmd) & 0xFF): 45 continuous, 15 query (the module
  goes to query mode and answers with one frame), 50–53 mode, 25 save config, AE/AF 9600/115200
  baud. A pty has no baud rate, so a baud change is only recorded (``baud``); the pacing stays
  at the wire rate the emulator was made with. A bad checksum or an unknown command is ignored
  and counted.
* Pacing: frames are delivered as a 9600-baud wire would, 8.33 ms per frame, each whole when its
  last byte would have arrived; a frame never starts before the previous one has left.
* Geometry: the sensor sits at the rear end of the rails looking forward at the battery carrier,
  ``distance_mm = (slider_m + 0.20) * 1000`` + noise (seeded), so slider −0.14..0.14 m reads
  60..340 mm.
* Fault injection: ``garbage_prob`` — before a frame, with this probability, 1..7 random bytes.
"""

from __future__ import annotations

import threading
from typing import Optional

import numpy as np

from .pty_link import PtyLink

FRAME_HEAD = b"\x5a\x5a\x15\x03"
CMD_HEAD = 0xA5
CMD_CONTINUOUS, CMD_QUERY, CMD_SAVE = 0x45, 0x15, 0x25
CMD_MODE = {0x50: 0, 0x51: 1, 0x52: 2, 0x53: 3}
CMD_BAUD = {0xAE: 9600, 0xAF: 115200}
# mode -> (period s, noise sigma m)
MODES = {0: (0.035, 0.020), 1: (0.022, 0.015), 2: (0.200, 0.005), 3: (0.035, 0.010)}
DEFAULT_MODE = 2
REAR_OFFSET_M = 0.20  # sensor to the battery carrier at slider 0
MAX_BEHIND_S = 1.0  # a stalled thread skips the frames it missed rather than sending them in a burst


def gy53_frame(distance_mm: int, mode: int) -> bytes:
    d = max(0, min(0xFFFF, int(distance_mm)))
    body = FRAME_HEAD + bytes((d >> 8, d & 0xFF, mode & 0xFF))
    return body + bytes((sum(body) & 0xFF,))


def gy53_command(cmd: int) -> bytes:
    return bytes((CMD_HEAD, cmd, (CMD_HEAD + cmd) & 0xFF))


class Gy53:
    """The module, sans-IO. ``slider_m`` is set by the simulator (a float: one assignment, no
    lock needed); ``feed`` and ``poll`` run on the pty thread and return ``[(t_write, bytes)]``."""

    def __init__(self, seed: int = 0, mode: int = DEFAULT_MODE, garbage_prob: float = 0.0,
                 wire_baud: int = 9600, slider_m: float = 0.0):
        if mode not in MODES:
            raise ValueError(f"gy53: mode must be 0..3, got {mode!r}")
        if not 0.0 <= garbage_prob <= 1.0:
            raise ValueError(f"gy53: garbage_prob must be in [0, 1], got {garbage_prob!r}")
        self.mode = mode
        self.continuous = True  # power-on default (devices.md §3)
        self.baud = 9600
        self.saved: Optional[dict] = None
        self.garbage_prob = float(garbage_prob)
        self.byte_time_s = 10.0 / wire_baud  # 8N1: ten bit times a byte
        self.slider_m = float(slider_m)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._buf = bytearray()
        self._next_sample_s: Optional[float] = None
        self._wire_free_s = 0.0
        self.stats = {"frames": 0, "garbage_bytes": 0, "commands": 0, "bad_checksum": 0,
                      "unknown_cmd": 0, "skipped_frames": 0}

    @property
    def period_s(self) -> float:
        return MODES[self.mode][0]

    def distance_mm(self) -> int:
        sigma = MODES[self.mode][1]
        return int(round((self.slider_m + REAR_OFFSET_M + sigma * self._rng.standard_normal()) * 1000.0))

    def _emit(self, t_sample_s: float) -> list[tuple[float, bytes]]:
        """A frame measured at ``t_sample_s``, delivered when its last byte is through the wire."""
        data = b""
        if self.garbage_prob and self._rng.random() < self.garbage_prob:
            data = self._rng.integers(0, 256, int(self._rng.integers(1, 8)), dtype=np.uint8).tobytes()
            self.stats["garbage_bytes"] += len(data)
        data += gy53_frame(self.distance_mm(), self.mode)
        self.stats["frames"] += 1
        t = max(t_sample_s, self._wire_free_s) + len(data) * self.byte_time_s
        self._wire_free_s = t
        return [(t, data)]

    def poll(self, now_s: float) -> tuple[list[tuple[float, bytes]], Optional[float]]:
        """Frames sampled up to ``now_s`` (continuous mode) and when to poll next."""
        out: list[tuple[float, bytes]] = []
        with self._lock:
            if not self.continuous:
                self._next_sample_s = None
                return out, None
            if self._next_sample_s is None:
                self._next_sample_s = now_s
            if now_s - self._next_sample_s > MAX_BEHIND_S:
                missed = int((now_s - self._next_sample_s) / self.period_s)
                self.stats["skipped_frames"] += missed
                self._next_sample_s += missed * self.period_s
            while self._next_sample_s <= now_s:
                out += self._emit(self._next_sample_s)
                self._next_sample_s += self.period_s
            return out, self._next_sample_s

    def feed(self, data: bytes, now_s: float) -> list[tuple[float, bytes]]:
        out: list[tuple[float, bytes]] = []
        with self._lock:
            buf = self._buf
            buf += data
            while True:
                start = buf.find(CMD_HEAD)
                if start < 0:
                    buf.clear()
                    break
                del buf[:start]
                if len(buf) < 3:
                    break
                cmd, chk = buf[1], buf[2]
                if (CMD_HEAD + cmd) & 0xFF != chk:
                    self.stats["bad_checksum"] += 1
                    del buf[:1]
                    continue
                del buf[:3]
                out += self._command(cmd, now_s)
        return out

    def _command(self, cmd: int, now_s: float) -> list[tuple[float, bytes]]:
        self.stats["commands"] += 1
        if cmd == CMD_CONTINUOUS:
            if not self.continuous:
                self.continuous = True
                self._next_sample_s = now_s
        elif cmd == CMD_QUERY:
            self.continuous = False
            self._next_sample_s = None
            return self._emit(now_s)
        elif cmd in CMD_MODE:
            self.mode = CMD_MODE[cmd]
            if self.continuous:
                self._next_sample_s = now_s + self.period_s
        elif cmd == CMD_SAVE:
            self.saved = {"mode": self.mode, "continuous": self.continuous, "baud": self.baud}
        elif cmd in CMD_BAUD:
            self.baud = CMD_BAUD[cmd]
        else:
            self.stats["commands"] -= 1
            self.stats["unknown_cmd"] += 1
        return []


class PtyGy53:
    """A ``Gy53`` on a pty (its own thread, on the wall clock: the module has its own oscillator)."""

    def __init__(self, sensor: Gy53, link_path=None):
        self.sensor = sensor
        self._link = PtyLink(sensor.feed, sensor.poll, link_path=link_path, name="gy53")

    @property
    def path(self) -> str:
        return self._link.path

    @property
    def link(self) -> Optional[str]:
        return self._link.link

    @property
    def stats(self) -> dict:
        return {**self.sensor.stats, "pty": dict(self._link.stats)}

    def close(self) -> None:
        self._link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
