"""PX4's TIMESYNC (src/lib/timesync/Timesync.cpp, mavlink_timesync.cpp; px4-wire.md §4.1).

Requests (tc1 = 0) are answered at once with our time in ns; replies to our own 10 Hz requests
feed a double-exponential offset filter. Samples with RTT ≥ 10 ms are thrown away; the filter
counts as converged after 500 good samples, and only then are remote stamps translated
(`sync_stamp`), otherwise the arrival time stands in for the sample time.
"""

from __future__ import annotations

MAX_RTT_SAMPLE_US = 10_000
MAX_DEVIATION_SAMPLE_US = 100_000
MAX_CONSECUTIVE_HIGH_DEVIATION = 5
MAX_CONSECUTIVE_HIGH_RTT = 5
CONVERGENCE_WINDOW = 500
ALPHA_GAIN_INITIAL, ALPHA_GAIN_FINAL = 0.05, 0.003
BETA_GAIN_INITIAL, BETA_GAIN_FINAL = 0.05, 0.003


class Timesync:
    def __init__(self):
        self.reset_filter()
        self.rtt_us = 0
        self.warnings: list[str] = []

    def reset_filter(self) -> None:
        self.sequence = 0
        self.offset_us = 0.0
        self.skew_us = 0.0
        self.high_rtt_count = 0
        self.high_deviation_count = 0

    @property
    def converged(self) -> bool:
        return self.sequence >= CONVERGENCE_WINDOW

    def request(self, mav, now_us: int):
        return mav.timesync_encode(0, now_us * 1000)

    def handle(self, msg, mav, now_us: int):
        """TIMESYNC in → the reply to send (for requests) or None."""
        if msg.tc1 == 0:
            return mav.timesync_encode(now_us * 1000, msg.ts1)
        if msg.tc1 > 0:
            self.update(now_us, msg.tc1, msg.ts1)
        return None

    def update(self, now_us: int, remote_ns: int, originate_ns: int) -> None:
        rtt_us = now_us - originate_ns // 1000
        if rtt_us < 0:
            return  # not a reply to one of ours (stamp from the future)
        self.rtt_us = rtt_us
        offset_us = (originate_ns // 1000 + now_us - 2 * (remote_ns // 1000)) / 2
        if rtt_us >= MAX_RTT_SAMPLE_US:
            self.high_rtt_count += 1
            if self.high_rtt_count > MAX_CONSECUTIVE_HIGH_RTT:
                self.high_rtt_count = 0
                self.warnings.append("RTT too high for timesync")
            return
        self.high_rtt_count = 0
        if self.converged and abs(self.offset_us - offset_us) > MAX_DEVIATION_SAMPLE_US:
            self.high_deviation_count += 1
            if self.high_deviation_count > MAX_CONSECUTIVE_HIGH_DEVIATION:
                self.warnings.append("Time jump detected. Resetting time synchroniser.")
                self.reset_filter()
            return
        self.high_deviation_count = 0
        if self.sequence == 0:
            self.offset_us = offset_us
            self.skew_us = 0.0
        else:
            p = min(self.sequence / CONVERGENCE_WINDOW, 1.0)
            alpha = ALPHA_GAIN_INITIAL * (1 - p) + ALPHA_GAIN_FINAL * p
            beta = BETA_GAIN_INITIAL * (1 - p) + BETA_GAIN_FINAL * p
            prev = self.offset_us
            self.offset_us = alpha * offset_us + (1 - alpha) * (prev + self.skew_us)
            self.skew_us = beta * (self.offset_us - prev) + (1 - beta) * self.skew_us
        self.sequence += 1

    def sync_stamp(self, remote_us: int, now_us: int) -> int:
        """A remote stamp in our time; the arrival time until converged (and never in the future)."""
        if not self.converged:
            return now_us
        local = int(remote_us + self.offset_us)
        return min(local, now_us) if local > 0 else now_us
