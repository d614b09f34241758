"""A minimal PX4 stand-in for the daemon's integration tests (a stand-in, not the simulator).

It answers on the wire the way PX4 SITL does for what the hover mission uses: HEARTBEAT with
PX4's custom_mode, LOCAL_POSITION_NED, ATTITUDE, EXTENDED_SYS_STATE, COMMAND_LONG (arm, DO_SET_MODE
in PX4's main/sub form, NAV_LAND) with COMMAND_ACK, PARAM_REQUEST_READ / PARAM_SET with
PARAM_VALUE (INT32 bytewise), TIMESYNC. Arming needs OFFBOARD and a live setpoint stream (real
PX4 without RC refuses to arm in POSCTL); OFFBOARD needs the stream while armed. Kinematics are a point that follows the velocity
(or position) setpoint; landing descends at 0.5 m/s and disarms on the ground.

STANDIN_PARAMS='{"EKF2_EV_CTRL": 0}' overrides parameter values.

Usage: python daemon_standin.py  → prints {"port": N} once bound to udp 127.0.0.1:N, then runs
until stdin closes or SIGTERM.
"""

import json
import os
import select
import signal
import struct
import sys
import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

OFFBOARD = 6 << 16
POSCTL = 3 << 16
AUTO_LAND = (4 << 16) | (6 << 24)
PARAMS = {
    # as the airframe (sitl/px4/airframes/22080_aerograsp_hexa_x) and config.toml's [ekf2]
    "EKF2_EV_CTRL": ("i", 15),
    "EKF2_HGT_REF": ("i", 3),
    "EKF2_EV_DELAY": ("f", 140.0),
    "COM_OF_LOSS_T": ("f", 1.0),
    "COM_OBL_RC_ACT": ("i", 4),
}


# Tests start the stand-in with other values to exercise the daemon's EKF2 preflight.
for _name, _value in json.loads(os.environ.get("STANDIN_PARAMS", "{}")).items():
    PARAMS[_name] = (PARAMS[_name][0], _value)


def wire(kind, value):
    if kind == "i":
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], mav.MAV_PARAM_TYPE_INT32
    return float(value), mav.MAV_PARAM_TYPE_REAL32


def main():
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=1, source_component=1, dialect="common")
    port = conn.port.getsockname()[1]
    print(json.dumps({"port": port}), flush=True)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    armed, mode = False, POSCTL
    p = [0.0, 0.0, 0.0]
    v_sp = [0.0, 0.0, 0.0]
    pos_sp = None
    last_sp = 0.0
    t0 = time.monotonic()
    next_hb = next_pos = 0.0
    have_peer = False
    while not stop:
        now = time.monotonic()
        if select.select([sys.stdin], [], [], 0)[0] and not sys.stdin.readline():
            break
        msg = conn.recv_match(blocking=True, timeout=0.01)
        if msg is not None:
            have_peer = True
            t = msg.get_type()
            if t == "SET_POSITION_TARGET_LOCAL_NED":
                last_sp = now
                if msg.type_mask & 7 == 0:
                    pos_sp, v_sp = [msg.x, msg.y, msg.z], [0.0, 0.0, 0.0]
                else:
                    pos_sp, v_sp = None, [msg.vx, msg.vy, msg.vz]
            elif t == "COMMAND_LONG":
                result = mav.MAV_RESULT_ACCEPTED
                streaming = now - last_sp < 0.5
                if msg.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                    # as real PX4 without RC: POSCTL needs manual control, OFFBOARD a live stream
                    if msg.param1 == 1 and (mode != OFFBOARD or not streaming):
                        result = mav.MAV_RESULT_TEMPORARILY_REJECTED
                        conn.mav.statustext_send(3, b"Arming denied: Resolve system health failures first")
                    else:
                        armed = msg.param1 == 1
                        if armed:
                            conn.mav.statustext_send(6, b"Armed by external command")
                elif msg.command == mav.MAV_CMD_DO_SET_MODE:
                    want = (int(msg.param2) << 16) | (int(msg.param3) << 24)
                    if want == OFFBOARD and armed and not streaming:
                        result = mav.MAV_RESULT_TEMPORARILY_REJECTED
                    else:
                        mode = want
                elif msg.command == mav.MAV_CMD_NAV_LAND:
                    mode = AUTO_LAND
                else:
                    result = mav.MAV_RESULT_UNSUPPORTED
                conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
            elif t in ("PARAM_REQUEST_READ", "PARAM_SET"):
                name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
                name = name.rstrip("\x00")
                if name in PARAMS:
                    kind, value = PARAMS[name]
                    if t == "PARAM_SET":
                        value = struct.unpack("<i", struct.pack("<f", msg.param_value))[0] if kind == "i" else msg.param_value
                        PARAMS[name] = (kind, value)
                    f, ty = wire(kind, value)
                    conn.mav.param_value_send(name.encode(), f, ty, len(PARAMS), list(PARAMS).index(name))
            elif t == "TIMESYNC" and msg.tc1 == 0:
                conn.mav.timesync_send(int(time.monotonic_ns()), msg.ts1)
        # Kinematics at the loop rate.
        dt = 0.01
        if armed:
            if mode == AUTO_LAND:
                vel = [0.0, 0.0, 0.5]
            elif mode == OFFBOARD and now - last_sp < 1.0:
                vel = v_sp if pos_sp is None else [max(-1.0, min(1.0, (pos_sp[i] - p[i]) * 1.0)) for i in range(3)]
            else:
                vel = [0.0, 0.0, 0.0]
            for i in range(3):
                p[i] += vel[i] * dt
            if p[2] >= 0.0:
                p[2] = 0.0
                if mode == AUTO_LAND:
                    armed = False
                    mode = POSCTL
                    conn.mav.statustext_send(6, b"Landing detected")
        if not have_peer:
            continue
        if now >= next_hb:
            next_hb = now + 0.5
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
            conn.mav.heartbeat_send(mav.MAV_TYPE_HEXAROTOR, mav.MAV_AUTOPILOT_PX4, base, mode, mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY)
        if now >= next_pos:
            next_pos = now + 0.05
            tb = int((now - t0) * 1000)
            conn.mav.local_position_ned_send(tb, p[0], p[1], p[2], 0.0, 0.0, 0.0)
            conn.mav.attitude_send(tb, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            on_ground = p[2] >= -0.02
            landed = mav.MAV_LANDED_STATE_ON_GROUND if on_ground else mav.MAV_LANDED_STATE_IN_AIR
            conn.mav.extended_sys_state_send(0, landed)


if __name__ == "__main__":
    main()
