"""PX4's TIMESYNC filter, sans-IO: RTT gate, 500-sample convergence, sync_stamp before/after."""

from aerograsp_sitl.px4.timesync import CONVERGENCE_WINDOW, Timesync

OFFSET_US = 7_000_000  # remote clock = local − 7 s


def exchange(ts: Timesync, now_us: int, rtt_us: int):
    originate_ns = (now_us - rtt_us) * 1000
    remote_ns = (now_us - rtt_us // 2 - OFFSET_US) * 1000
    ts.update(now_us, remote_ns, originate_ns)


def test_converges_after_500_good_samples_and_translates_stamps():
    ts = Timesync()
    now = 10_000_000
    for i in range(CONVERGENCE_WINDOW - 1):
        now += 100_000
        exchange(ts, now, 2_000)
    assert not ts.converged
    assert ts.sync_stamp(1_000_000, now) == now, "until converged the arrival time stands in"
    now += 100_000
    exchange(ts, now, 2_000)
    assert ts.converged
    remote = now - OFFSET_US - 50_000
    assert abs(ts.sync_stamp(remote, now) - (now - 50_000)) < 500


def test_samples_with_rtt_over_10ms_are_ignored():
    ts = Timesync()
    now = 10_000_000
    for _ in range(600):
        now += 100_000
        exchange(ts, now, 12_000)
    assert ts.sequence == 0 and not ts.converged
    assert "RTT too high for timesync" in ts.warnings


def test_answers_requests():
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, 1, 1)
    ts = Timesync()
    reply = ts.handle(mav.timesync_encode(0, 42), mav, 5_000_000)
    assert reply.tc1 == 5_000_000_000 and reply.ts1 == 42
