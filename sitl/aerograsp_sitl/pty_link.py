"""One pseudo-terminal served by one thread: the wire of an emulated serial device.

Owns the pty pair, the optional symlink to its slave, and the thread that reads what the host
writes and writes the device's bytes at the times the device model asks for. The device models
(``servo_bus.ServoBus``, ``gy53_emu.Gy53``) are sans-IO; this is their only contact with a file
descriptor, so the protocol code is tested without threads and the threading is written once.

Why a pty: the daemon opens a path and talks termios to it exactly as it does to
``/dev/ttyTHS2`` on the vehicle; nothing in the daemon knows it is simulated.

Choices that keep the thread alive whatever the host does:

* The slave fd stays open here for the pty's whole life: without it, a host that closes the port
  makes every read of the master fail with EIO until someone opens it again.
* The master is non-blocking: a host that writes but never reads fills the pty's buffer (about
  4 KiB), and a blocking write would then stall the device. A full buffer is treated as a UART
  overrun: the oldest unread input is flushed (``overruns``) and the write retried once; what still
  does not fit is dropped (``tx_dropped``), as bytes on a wire nobody listens to are.
* Every exception inside the loop is caught and counted (``errors``, ``last_error``).
"""

from __future__ import annotations

import errno
import heapq
import itertools
import os
import select
import termios
import threading
import time
import tty
from pathlib import Path
from typing import Callable, Iterable, Optional

# (time to write, bytes); the device models speak in these
Emission = tuple[float, bytes]
RxHandler = Callable[[bytes, float], Iterable[Emission]]
# returns (emissions due now or later, the time it wants to be polled next or None)
PollHandler = Callable[[float], tuple[Iterable[Emission], Optional[float]]]

IDLE_WAKE_S = 0.1  # the longest the thread sleeps without a reason, so close() is prompt anyway


class PtyLink:
    def __init__(self, on_rx: RxHandler, poll: PollHandler | None = None, link_path=None,
                 name: str = "pty"):
        self._on_rx = on_rx
        self._poll = poll
        self.name = name
        self._master, self._slave = os.openpty()
        try:
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.path = os.ttyname(self._slave)
            self.link: str | None = None
            if link_path is not None:
                self.link = str(link_path)
                _replace_symlink(self.path, self.link)
        except BaseException:
            os.close(self._master)
            os.close(self._slave)
            raise
        self._wake_r, self._wake_w = os.pipe()
        self._heap: list[tuple[float, int, bytes]] = []
        self._seq = itertools.count()
        self._stop = threading.Event()
        self.stats = {"rx_bytes": 0, "tx_bytes": 0, "tx_dropped": 0, "overruns": 0, "errors": 0,
                      "last_error": None, "max_write_late_ms": 0.0}
        self._thread = threading.Thread(target=self._run, name=f"pty-{name}", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------------------------------
    def _push(self, emissions: Iterable[Emission]) -> None:
        for t, data in emissions:
            if data:
                heapq.heappush(self._heap, (float(t), next(self._seq), bytes(data)))

    def _read_all(self) -> bytes:
        chunks = []
        while True:
            try:
                chunk = os.read(self._master, 4096)
            except BlockingIOError:
                break
            except OSError as e:
                if e.errno == errno.EIO:  # cannot happen while we hold the slave; be safe anyway
                    break
                raise
            if not chunk:
                break
            chunks.append(chunk)
            if len(chunk) < 4096:
                break
        return b"".join(chunks)

    def _write(self, data: bytes) -> None:
        for attempt in (0, 1):
            try:
                n = os.write(self._master, data)
            except BlockingIOError:
                n = 0
            self.stats["tx_bytes"] += n
            data = data[n:]
            if not data:
                return
            if attempt == 0:
                # nobody reads the host side: drop its oldest unread input, as a UART overrun does
                termios.tcflush(self._slave, termios.TCIFLUSH)
                self.stats["overruns"] += 1
        self.stats["tx_dropped"] += len(data)

    def _run(self) -> None:
        next_poll: float | None = time.monotonic() if self._poll else None
        while not self._stop.is_set():
            try:
                now = time.monotonic()
                timeout = IDLE_WAKE_S
                if self._heap:
                    timeout = min(timeout, self._heap[0][0] - now)
                if next_poll is not None:
                    timeout = min(timeout, next_poll - now)
                readable, _, _ = select.select([self._master, self._wake_r], [], [], max(0.0, timeout))
                now = time.monotonic()
                if self._master in readable:
                    data = self._read_all()
                    if data:
                        self.stats["rx_bytes"] += len(data)
                        self._push(self._on_rx(data, now))
                        if self._poll is not None:
                            next_poll = now  # a command may have changed the device's timing
                if self._wake_r in readable:
                    os.read(self._wake_r, 64)
                if next_poll is not None and now >= next_poll:
                    emissions, next_poll = self._poll(now)
                    self._push(emissions)
                now = time.monotonic()
                while self._heap and self._heap[0][0] <= now:
                    t, _, data = heapq.heappop(self._heap)
                    late_ms = (now - t) * 1000.0
                    if late_ms > self.stats["max_write_late_ms"]:
                        self.stats["max_write_late_ms"] = round(late_ms, 3)
                    self._write(data)
            except Exception as e:  # noqa: BLE001 - the device must outlive any input
                self.stats["errors"] += 1
                self.stats["last_error"] = repr(e)
                time.sleep(0.001)

    # ---------------------------------------------------------------------------------------
    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        self._thread.join(timeout=2.0)
        if self.link is not None:
            try:
                if os.path.islink(self.link) and os.readlink(self.link) == self.path:
                    os.unlink(self.link)
            except OSError:
                pass
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _replace_symlink(target: str, link: str) -> None:
    """Point ``link`` at ``target``, replacing an old symlink (a stale one from a killed run) but
    never a real file."""
    p = Path(link)
    if p.exists() and not p.is_symlink():
        raise FileExistsError(f"pty link {link} exists and is not a symlink")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        tmp.unlink()
    except FileNotFoundError:
        pass
    os.symlink(target, tmp)
    os.replace(tmp, p)
