"""UDP link as PX4's mavlink module runs it on the offboard port.

PX4 binds its local port (14580), sends to a configured remote (127.0.0.1:14540) from the start,
drops everything it receives until it has learned a partner, then locks onto the first sender's
IP:port for good (px4-wire.md §3.1). The protocol follows MAV_PROTO_VER: 0 talks MAVLink 1 until
it hears a MAVLink 2 frame, then switches for good (`set_proto_version(2)`, PX4 <= v1.16's
default); 1 always MAVLink 1; 2 always MAVLink 2 (current PX4). Messages with ids above 255 cannot
go out as MAVLink 1 and are skipped, as PX4 does.
"""

from __future__ import annotations

import socket
import sys

from pymavlink.dialects.v20 import common as mavlink

PX4_SYSID = 1
PX4_COMPID = 1


def parse_udp_address(text: str) -> tuple[str, int]:
    """`HOST:PORT` or `udp:HOST:PORT` (also udpin:/udpout:) to a socket address."""
    body = text
    for prefix in ("udpin:", "udpout:", "udp:"):
        if body.startswith(prefix):
            body = body[len(prefix):]
            break
    host, sep, port_text = body.rpartition(":")
    if not sep or not host:
        raise ValueError(f"udp address {text!r}: expected HOST:PORT")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"udp address {text!r}: port {port_text!r} is not a number") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"udp address {text!r}: port {port} out of range")
    return host, port


class UdpLink:
    """One UDP MAVLink endpoint with PX4's partner lock and protocol switch."""

    def __init__(self, listen: tuple[str, int], remote: tuple[str, int],
                 sysid: int = PX4_SYSID, compid: int = PX4_COMPID, proto_ver: int = 2):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(listen)
        self.sock.setblocking(False)
        self.remote = remote
        self.partner: tuple[str, int] | None = None
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.proto_ver = proto_ver
        self.mavlink2 = proto_ver == 2
        self.rx_packets = 0
        self.dropped_before_partner = 0
        self.dropped_foreign = 0

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def fileno(self) -> int:
        return self.sock.fileno()

    def reset_partner(self) -> None:
        """A reboot forgets the partner and the protocol version, as a restarted PX4 does."""
        self.partner = None
        self.mavlink2 = self.proto_ver == 2

    def receive(self) -> list:
        """Every message waiting on the socket from the partner (learning it on the first packet)."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionRefusedError:
                continue
            if self.partner is None:
                # PX4 adopts the first sender at once while its remote is still the localhost default.
                self.partner = addr
            elif addr != self.partner:
                self.dropped_foreign += 1
                continue
            self.rx_packets += 1
            if data[:1] == b"\xfd" and self.proto_ver == 0:
                self.mavlink2 = True
            try:
                msgs = self.mav.parse_buffer(data) or []
            except mavlink.MAVError:
                continue
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    continue
                out.append(msg)

    def send(self, msg) -> bool:
        """Pack and send one message; False when it cannot go out (v1 and id > 255)."""
        if not self.mavlink2 and msg.get_msgId() > 255:
            return False
        try:
            data = msg.pack(self.mav, force_mavlink1=not self.mavlink2)
        except Exception as e:  # a field out of range must not stop the simulator, but is a bug
            print(f"link: cannot pack {msg.get_type()}: {e}", file=sys.stderr)
            return False
        target = self.partner or self.remote
        try:
            self.sock.sendto(data, target)
        except OSError:
            return False
        return True

    def close(self) -> None:
        self.sock.close()
