"""The PX4 stand-in: what PX4 SITL shows on its offboard MAVLink port (14580 -> 14540).

Sans-IO cores (params, timesync, offboard decoding, commander, EKF, stream scheduling) tied together
by `autopilot.Autopilot`, which takes decoded MAVLink messages and the time, and returns messages to
send. `link.UdpLink` is the thin socket shell. Facts come from shared/reference/px4-wire.md.
"""
