"""Stream rates of PX4's ONBOARD mavlink mode and MAV_CMD_SET_MESSAGE_INTERVAL (px4-wire.md §3.2, §4.3).

HEARTBEAT runs at a fixed 1 Hz that SET_MESSAGE_INTERVAL cannot change (FAILED); an interval > 0
sets the rate to 1e6/interval, −1 stops the stream, 0 restores PX4's default.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

# name → (message id, default Hz in ONBOARD mode)
ONBOARD_RATES_HZ = {
    "HEARTBEAT": (mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1.0),
    "TIMESYNC": (mavlink.MAVLINK_MSG_ID_TIMESYNC, 10.0),
    "ATTITUDE": (mavlink.MAVLINK_MSG_ID_ATTITUDE, 100.0),
    "ATTITUDE_QUATERNION": (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50.0),
    "LOCAL_POSITION_NED": (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0),
    "ODOMETRY": (mavlink.MAVLINK_MSG_ID_ODOMETRY, 30.0),
    "ALTITUDE": (mavlink.MAVLINK_MSG_ID_ALTITUDE, 10.0),
    "DISTANCE_SENSOR": (mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR, 10.0),
    "EXTENDED_SYS_STATE": (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
    "SYS_STATUS": (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 5.0),
    "ESTIMATOR_STATUS": (mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 1.0),
    "POSITION_TARGET_LOCAL_NED": (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 10.0),
    "HOME_POSITION": (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0.5),
    "BATTERY_STATUS": (mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, 0.5),
}
# Streams PX4 knows but this stand-in has no data for (no GNSS, no RC, ...): PX4 takes their
# SET_MESSAGE_INTERVAL and then sends nothing, because their uORB topics never update.
SILENT_STREAMS = {
    "GPS_RAW_INT": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, "GLOBAL_POSITION_INT": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "GPS_GLOBAL_ORIGIN": mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, "GPS2_RAW": mavlink.MAVLINK_MSG_ID_GPS2_RAW,
    "RC_CHANNELS": mavlink.MAVLINK_MSG_ID_RC_CHANNELS, "HIGHRES_IMU": mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
    "VFR_HUD": mavlink.MAVLINK_MSG_ID_VFR_HUD, "ATTITUDE_TARGET": mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET,
    "SERVO_OUTPUT_RAW": mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, "VIBRATION": mavlink.MAVLINK_MSG_ID_VIBRATION,
    "SYSTEM_TIME": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, "NAV_CONTROLLER_OUTPUT": mavlink.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
}
NAME_BY_ID = {mid: name for name, (mid, _) in ONBOARD_RATES_HZ.items()}
SILENT_BY_ID = {mid: name for name, mid in SILENT_STREAMS.items()}


class StreamScheduler:
    def __init__(self):
        self.rate_hz = {name: hz for name, (_, hz) in ONBOARD_RATES_HZ.items()}
        self.next_due_s = {name: 0.0 for name in self.rate_hz}
        self.silent_hz: dict[str, float] = {}

    def due(self, now_s: float) -> list[str]:
        out = []
        for name, hz in self.rate_hz.items():
            if hz <= 0:
                continue
            nxt = self.next_due_s[name]
            if now_s >= nxt:
                out.append(name)
                period = 1.0 / hz
                nxt += period
                self.next_due_s[name] = nxt if nxt > now_s else now_s + period
        return out

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> bool:
        """SET_MESSAGE_INTERVAL; False means FAILED (HEARTBEAT or an id we do not stream)."""
        if int(msg_id) in SILENT_BY_ID:
            self.silent_hz[SILENT_BY_ID[int(msg_id)]] = 1e6 / interval_us if interval_us > 0 else 0.0
            return True
        name = NAME_BY_ID.get(int(msg_id))
        if name is None or name == "HEARTBEAT":
            return False
        if interval_us > 0:
            self.rate_hz[name] = 1e6 / interval_us
        elif interval_us < 0:
            self.rate_hz[name] = 0.0
        else:
            self.rate_hz[name] = ONBOARD_RATES_HZ[name][1]
        self.next_due_s[name] = now_s
        return True

    def interval_us(self, msg_id: int) -> int:
        """For MESSAGE_INTERVAL: −1 stopped, 0 not available."""
        name = NAME_BY_ID.get(int(msg_id))
        if name is None:
            return 0
        hz = self.rate_hz[name]
        return int(round(1e6 / hz)) if hz > 0 else -1
