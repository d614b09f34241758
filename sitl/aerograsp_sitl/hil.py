"""PX4's simulator MAVLink (simulator_mavlink) from the simulator's side: the TCP server on
4560+N, the sensor messages it sends and the motor commands it reads back.

Why a server: PX4's ``simulator_mavlink`` is a TCP *client* that connects to ``localhost:4560+N``
at boot and waits until it is accepted (Gazebo Classic and jMAVSim are servers too). Lockstep:
PX4's clock is the ``time_usec`` of HIL_SENSOR from IMU id 0 (``SimulatorMavlink.cpp``
``handle_message_hil_sensor`` sets CLOCK_MONOTONIC from it), and PX4 answers each with
HIL_ACTUATOR_CONTROLS, one step late. So the simulator keeps sending HIL_SENSOR without waiting
until the first answer has arrived (PX4-SITL_gazebo-classic PR 257), then waits for *a* new answer
after each send (waiting for one answer per message sent stalls: they lag by one).

``HilSensors`` is sans-IO (time in, messages out): IMU (accel, gyro) every call, magnetometer at
100 Hz, barometer at 50 Hz, each with the ``fields_updated`` bits PX4 reads
(``SensorSource`` in ``SimulatorMavlink.hpp``: ACCEL 0b111, GYRO 0b111000, MAG 0b111000000, BARO
0b1101000000000), and DISTANCE_SENSOR (cm, downward, PITCH_270) when the rangefinder has a new
reading. No HIL_GPS: the vehicle flies indoors, its position comes from the VIO through the
daemon. ``HilServer`` is the thin socket shell.
"""

from __future__ import annotations

import math
import select
import socket
import time
from typing import Optional

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111000
FIELDS_MAG = 0b111000000
FIELDS_BARO = 0b1101000000000
MAG_PERIOD_S = 0.01
BARO_PERIOD_S = 0.02
# Earth's field in NED (gauss): an indoor lab at mid latitude (about Zurich's, 0.21 N, 0.015 E,
# 0.43 D); PX4 does not fuse it on this airframe (EKF2_MAG_TYPE 5) but its sensor checks see it.
MAG_NED_GAUSS = np.array([0.21, 0.015, 0.43])
HOME_ALT_AMSL_M = 488.0
SEA_LEVEL_HPA = 1013.25
SIM_COMPID = 51  # any id but PX4's; simulator_mavlink ignores it
PX4_NUM_MOTORS = 6
SEND_TIMEOUT_S = 1.0  # PX4 not reading for this long: the lockstep is stalled (counted, not fatal)


def pressure_hpa(alt_amsl_m: float) -> float:
    """ISA barometric formula (troposphere), the same one PX4's baro simulator inverts."""
    return SEA_LEVEL_HPA * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588


def rot_ned_to_body(q_body_to_ned) -> np.ndarray:
    """Rotation matrix taking NED vectors into body FRD (the transpose of q's matrix)."""
    w, x, y, z = (float(v) for v in q_body_to_ned)
    r = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return r.T


class HilSensors:
    """Makes the HIL messages for one IMU step from the world's sensors (sans-IO)."""

    def __init__(self, seed: int = 0, mag_noise_gauss: float = 0.002, baro_noise_m: float = 0.05,
                 baro_drift_m_per_sqrt_s: float = 0.002, accel_bias_mps2=(0.03, -0.02, 0.04),
                 range_max_m: float = 12.0, range_min_m: float = 0.1):
        self.rng = np.random.default_rng(seed + 17)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=SIM_COMPID)
        self.mag_noise = float(mag_noise_gauss)
        self.baro_noise_m = float(baro_noise_m)
        self.baro_drift_rate = float(baro_drift_m_per_sqrt_s)
        self.baro_drift_m = 0.0
        self.accel_bias = np.asarray(accel_bias_mps2, float)
        self.range_min_m = range_min_m
        self.range_max_m = range_max_m
        self.next_mag_s = 0.0
        self.next_baro_s = 0.0
        self.last_range_stamp: Optional[float] = None
        self.sensor_messages = 0

    def step(self, t_s: float, gyro_frd, accel_frd, q_body_to_ned, p_ned, range_m: Optional[float],
             range_stamp_s: Optional[float]) -> list:
        """Messages for simulated time ``t_s`` (HIL_SENSOR first, then DISTANCE_SENSOR if new)."""
        fields = FIELDS_ACCEL | FIELDS_GYRO
        mag = (0.0, 0.0, 0.0)
        if t_s + 1e-9 >= self.next_mag_s:
            self.next_mag_s = t_s + MAG_PERIOD_S
            m = rot_ned_to_body(q_body_to_ned) @ MAG_NED_GAUSS + self.mag_noise * self.rng.standard_normal(3)
            mag = tuple(float(v) for v in m)
            fields |= FIELDS_MAG
        abs_p, alt, temp = 0.0, 0.0, 20.0
        if t_s + 1e-9 >= self.next_baro_s:
            self.next_baro_s = t_s + BARO_PERIOD_S
            self.baro_drift_m += self.baro_drift_rate * math.sqrt(BARO_PERIOD_S) * self.rng.standard_normal()
            alt = HOME_ALT_AMSL_M - float(p_ned[2]) + self.baro_drift_m + self.baro_noise_m * self.rng.standard_normal()
            abs_p = pressure_hpa(alt)
            fields |= FIELDS_BARO
        acc = np.asarray(accel_frd, float) + self.accel_bias
        gyro = np.asarray(gyro_frd, float)
        out = [self.mav.hil_sensor_encode(
            int(round(t_s * 1e6)), float(acc[0]), float(acc[1]), float(acc[2]),
            float(gyro[0]), float(gyro[1]), float(gyro[2]), mag[0], mag[1], mag[2],
            float(abs_p), 0.0, float(alt), float(temp), fields, 0)]
        self.sensor_messages += 1
        if range_stamp_s is not None and range_stamp_s != self.last_range_stamp:
            self.last_range_stamp = range_stamp_s
            out.append(self.distance_sensor(t_s, range_m))
        return out

    def distance_sensor(self, t_s: float, range_m: Optional[float]):
        # out of range: PX4 convention is a reading above max_distance
        cm = int(round((self.range_max_m + 1.0) * 100)) if range_m is None else int(round(range_m * 100))
        cm = max(0, min(cm, 65535))
        quality = 0 if range_m is None else 100
        return self.mav.distance_sensor_encode(
            int(t_s * 1000) & 0xFFFFFFFF, int(self.range_min_m * 100), int(self.range_max_m * 100), cm,
            mavlink.MAV_DISTANCE_SENSOR_LASER, 0, mavlink.MAV_SENSOR_ROTATION_PITCH_270, 1, 0.0, 0.0,
            [0.0, 0.0, 0.0, 0.0], quality)


def motor_commands(msg) -> np.ndarray:
    """HIL_ACTUATOR_CONTROLS → the six motor commands in [0, 1] (PX4's motor order; 0 disarmed)."""
    u = np.asarray(msg.controls[:PX4_NUM_MOTORS], float)
    u = np.nan_to_num(u, nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(u, 0.0, 1.0)


class HilError(RuntimeError):
    pass


class HilServer:
    """TCP server for one PX4 instance's simulator_mavlink: blocking sends with a deadline,
    reads only what has arrived (select, then MSG_DONTWAIT)."""

    def __init__(self, port: int, host: str = "127.0.0.1"):
        self.listen_sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listen_sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listen_sock.bind((host, port))
        except OSError as e:
            self.listen_sock.close()
            raise HilError(f"hil: cannot listen on tcp {host}:{port} for PX4's simulator_mavlink: {e}") from e
        self.listen_sock.listen(1)
        self.port = self.listen_sock.getsockname()[1]
        self.host = host
        self.conn: Optional[socket.socket] = None
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self._mav_out = mavlink.MAVLink(None, srcSystem=1, srcComponent=SIM_COMPID)
        self.actuator_messages = 0
        self.last_actuator = None
        self.last_actuator_wall = None
        self.bad_bytes = 0
        self.send_timeouts = 0
        self.closed_by_px4 = False
        # HIL_ACTUATOR_CONTROLS counted when the current connection was made: lockstep waits
        # for PX4's answer only once PX4 has answered on this connection
        self._answers_at_accept = 0

    @property
    def answers_this_connection(self) -> int:
        return self.actuator_messages - self._answers_at_accept if self.conn is not None else 0

    def drop(self) -> None:
        """Forget PX4's connection (PX4 was killed): nothing is sent or read until ``try_accept``
        takes the next one; a fresh parser, so a half frame of the old stream cannot leak."""
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
        self.conn = None
        self.closed_by_px4 = False
        self.last_actuator = None
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True

    def try_accept(self) -> bool:
        """Take a waiting connection from PX4 without blocking; True once connected."""
        if self.conn is not None:
            return True
        self.listen_sock.setblocking(False)
        try:
            conn, _ = self.listen_sock.accept()
        except (BlockingIOError, socket.timeout):
            return False
        finally:
            self.listen_sock.setblocking(True)
        self._take(conn)
        return True

    def _take(self, conn: socket.socket) -> None:
        conn.setblocking(True)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(SEND_TIMEOUT_S)
        self.conn = conn
        self._answers_at_accept = self.actuator_messages

    def accept(self, timeout_s: float, alive=lambda: True) -> None:
        """Wait for PX4 to connect; ``alive()`` false (PX4 died) or the deadline → HilError."""
        deadline = time.monotonic() + timeout_s
        self.listen_sock.settimeout(0.2)
        while True:
            try:
                conn, _ = self.listen_sock.accept()
                break
            except socket.timeout:
                if not alive():
                    raise HilError(f"hil: PX4 exited before connecting to tcp {self.host}:{self.port}")
                if time.monotonic() > deadline:
                    raise HilError(f"hil: PX4's simulator_mavlink did not connect to tcp {self.host}:{self.port} "
                                   f"within {timeout_s:.0f} s (waited for the TCP connection from PX4)")
        self._take(conn)

    def send(self, msg) -> None:
        if self.conn is None or self.closed_by_px4:
            return
        try:
            # blocking with a deadline: a partial write of a non-blocking send could not be
            # finished without resending its first bytes, which would corrupt the stream
            self.conn.sendall(msg.pack(self._mav_out))
        except socket.timeout:
            self.send_timeouts += 1
        except OSError:
            self.closed_by_px4 = True

    def poll(self, timeout_s: float = 0.0) -> list:
        """Read what PX4 sent (waiting up to ``timeout_s`` for the first bytes); returns messages."""
        if self.conn is None or self.closed_by_px4:
            return []
        r, _, _ = select.select([self.conn], [], [], max(timeout_s, 0.0))
        if not r:
            return []
        out = []
        while True:
            try:
                data = self.conn.recv(65536, socket.MSG_DONTWAIT)
            except (BlockingIOError, socket.timeout):
                break
            except OSError:
                self.closed_by_px4 = True
                break
            if not data:
                self.closed_by_px4 = True
                break
            try:
                msgs = self.parser.parse_buffer(data) or []
            except mavlink.MAVError:
                self.bad_bytes += len(data)
                msgs = []
            for m in msgs:
                if m.get_type() == "HIL_ACTUATOR_CONTROLS":
                    self.actuator_messages += 1
                    self.last_actuator = m
                    self.last_actuator_wall = time.monotonic()
                out.append(m)
            if len(data) < 65536:
                break
        return out

    def wait_actuators(self, after_count: int, timeout_s: float) -> bool:
        """Wait until more than ``after_count`` HIL_ACTUATOR_CONTROLS have arrived."""
        deadline = time.monotonic() + timeout_s
        while self.actuator_messages <= after_count:
            left = deadline - time.monotonic()
            if left <= 0 or self.closed_by_px4:
                return False
            self.poll(left)
        return True

    def close(self) -> None:
        for s in (self.conn, self.listen_sock):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        self.conn = None
