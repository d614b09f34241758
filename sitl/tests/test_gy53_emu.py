"""The GY-53 emulator (gy53_emu.py): the vendor's frame bytes, the period and noise of each mode,
the host commands, 9600-baud pacing, garbage injection, and the same over a real pty."""

from __future__ import annotations

import time

import numpy as np
import pytest
import serial

from aerograsp_sitl.gy53_emu import MODES, Gy53, PtyGy53, gy53_command, gy53_frame


def parse_frames(data: bytes) -> list[tuple[int, int]]:
    """A host-side parser as the vendor's: sync on 5A 5A, type 0x15, plain-sum check."""
    out, i = [], 0
    while i + 8 <= len(data):
        if data[i] == 0x5A and data[i + 1] == 0x5A and data[i + 2] == 0x15 and data[i + 3] == 0x03:
            f = data[i:i + 8]
            if sum(f[:7]) & 0xFF == f[7]:
                out.append(((f[4] << 8) | f[5], f[6]))
                i += 8
                continue
        i += 1
    return out


def run(sensor: Gy53, t0: float, t1: float, step_s: float = 0.001):
    """Poll the sensor as the pty thread would; [(t_write, bytes)]."""
    out = []
    t = t0
    while t <= t1:
        out += sensor.poll(t)[0]
        t += step_s
    return out


def test_the_vendor_example_frame():
    assert gy53_frame(1077, 2) == bytes.fromhex("5A5A150304350207")
    assert gy53_frame(0x1234, 3)[4:7] == bytes((0x12, 0x34, 3))
    assert gy53_frame(70000, 0)[4:6] == b"\xff\xff"  # clamped, never wrapped


def test_command_bytes_match_the_manual():
    for cmd, sent in ((0x45, "A5 45 EA"), (0x15, "A5 15 BA"), (0x25, "A5 25 CA"), (0x50, "A5 50 F5"),
                      (0x51, "A5 51 F6"), (0x52, "A5 52 F7"), (0x53, "A5 53 F8"), (0xAE, "A5 AE 53"),
                      (0xAF, "A5 AF 54")):
        assert gy53_command(cmd) == bytes.fromhex(sent)


@pytest.mark.parametrize("mode", [0, 1, 2, 3])
def test_each_mode_has_its_period_and_noise(mode):
    sensor = Gy53(seed=1, mode=mode, slider_m=0.05)
    period, sigma = MODES[mode]
    out = run(sensor, 0.0, 400 * period, step_s=period / 7)
    frames = parse_frames(b"".join(b for _, b in out))
    assert len(frames) == len(out) and abs(len(frames) - 401) <= 1
    assert all(m == mode for _, m in frames)
    times = np.array([t for t, _ in out])
    assert np.allclose(np.diff(times), period, atol=1e-6)
    d = np.array([d for d, _ in frames], float)
    assert d.mean() == pytest.approx(250.0, abs=3 * sigma * 1000 / np.sqrt(len(d)) + 0.5)
    assert d.std() == pytest.approx(sigma * 1000, rel=0.15)


def test_power_on_is_continuous_high_precision_and_paced_as_9600_baud():
    sensor = Gy53(seed=2)
    out, next_s = sensor.poll(5.0)
    assert len(out) == 1 and next_s == pytest.approx(5.2)
    t, data = out[0]
    assert t == pytest.approx(5.0 + 8 * 10 / 9600)  # whole when its last byte is through the wire
    assert parse_frames(data)[0][1] == 2


def test_the_distance_is_the_slider_seen_from_the_rail_end():
    sensor = Gy53(seed=3, mode=2)
    for slider_m, expect_mm in ((-0.14, 60), (0.0, 200), (0.14, 340)):
        sensor.slider_m = slider_m
        ds = [parse_frames(sensor.feed(gy53_command(0x15), float(i))[0][1])[0][0] for i in range(200)]
        assert np.mean(ds) == pytest.approx(expect_mm, abs=1.5)


def test_mode_commands_change_the_mode_byte_and_the_period():
    sensor = Gy53(seed=4)
    sensor.poll(0.0)
    assert sensor.feed(gy53_command(0x51), 0.01) == []
    out = run(sensor, 0.01, 0.5)
    frames = parse_frames(b"".join(b for _, b in out))
    assert {m for _, m in frames} == {1}
    assert np.allclose(np.diff([t for t, _ in out]), 0.022, atol=1e-6)
    for cmd, mode in ((0x50, 0), (0x52, 2), (0x53, 3)):
        sensor.feed(gy53_command(cmd), 1.0)
        assert sensor.mode == mode and sensor.period_s == MODES[mode][0]
    assert sensor.stats["commands"] == 4


def test_query_mode_answers_one_frame_per_request_and_continuous_resumes():
    sensor = Gy53(seed=5, mode=1)
    run(sensor, 0.0, 0.1)
    out = sensor.feed(gy53_command(0x15), 0.2)
    assert len(out) == 1 and not sensor.continuous
    assert run(sensor, 0.2, 1.0) == []  # no more frames until asked
    # two queries at once: the second waits for the first to leave the wire
    a, b = sensor.feed(gy53_command(0x15) * 2, 2.0)
    assert b[0] - a[0] == pytest.approx(8 * 10 / 9600)
    sensor.feed(gy53_command(0x45), 3.0)
    assert sensor.continuous and len(run(sensor, 3.0, 3.5)) == pytest.approx(0.5 / 0.022, abs=1)


def test_save_and_baud_are_recorded():
    sensor = Gy53(seed=6)
    sensor.feed(gy53_command(0xAF) + gy53_command(0x53), 0.0)
    assert sensor.baud == 115200 and sensor.saved is None
    sensor.feed(gy53_command(0x25), 0.0)
    assert sensor.saved == {"mode": 3, "continuous": True, "baud": 115200}
    sensor.feed(gy53_command(0xAE), 0.0)
    assert sensor.baud == 9600 and sensor.saved["baud"] == 115200


def test_bad_commands_are_ignored_and_counted_and_the_parser_resyncs():
    sensor = Gy53(seed=7)
    assert sensor.feed(bytes.fromhex("A5 51 00") + b"\x13\x37" + bytes.fromhex("A5 77 1C"), 0.0) == []
    assert sensor.mode == 2
    assert sensor.stats["bad_checksum"] == 1 and sensor.stats["unknown_cmd"] == 1
    sensor.feed(b"\xa5", 0.0)  # a command split across reads
    sensor.feed(b"\x51\xf6", 0.0)
    assert sensor.mode == 1


def test_garbage_injection_leaves_frames_a_parser_recovers():
    sensor = Gy53(seed=8, mode=1, garbage_prob=0.5)
    out = run(sensor, 0.0, 22.0 * 0.2)
    stream = b"".join(b for _, b in out)
    assert sensor.stats["garbage_bytes"] > 0 and len(stream) > 8 * len(out)
    # random garbage can fake a frame now and then; nearly all real ones survive
    assert len(parse_frames(stream)) >= 0.95 * sensor.stats["frames"]


def test_a_stalled_caller_skips_missed_frames_instead_of_bursting():
    sensor = Gy53(seed=9, mode=1)
    sensor.poll(0.0)
    out, _ = sensor.poll(5.0)
    assert len(out) <= 1.0 / 0.022 + 2 and sensor.stats["skipped_frames"] > 150


def test_over_a_pty_frames_stream_and_commands_work(tmp_path):
    link = tmp_path / "ttyGY53"
    with PtyGy53(Gy53(seed=10, slider_m=0.1), link_path=link) as pty:
        with serial.Serial(str(link), 9600, timeout=0.05) as port:
            port.write(gy53_command(0x51))  # fast: 22 ms
            time.sleep(0.1)
            port.reset_input_buffer()
            t0 = time.monotonic()
            data = b""
            while time.monotonic() - t0 < 0.6:
                data += port.read(256)
            frames = parse_frames(data)
            # 0.6 s / 22 ms = 27; the reset may have cut one
            assert 22 <= len(frames) <= 30, len(frames)
            assert all(m == 1 for _, m in frames)
            assert np.mean([d for d, _ in frames]) == pytest.approx(300, abs=10)
            port.write(gy53_command(0x15))
            time.sleep(0.1)
            port.reset_input_buffer()
            port.write(gy53_command(0x15))
            got = b""
            deadline = time.monotonic() + 1.0
            while len(got) < 8 and time.monotonic() < deadline:
                got += port.read(8)
            assert len(parse_frames(got)) == 1
            port.timeout = 0.2
            assert port.read(8) == b""  # query mode: nothing unasked
        assert pty.stats["pty"]["errors"] == 0
