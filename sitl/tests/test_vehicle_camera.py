"""Camera tests: the D435 stand-in sees the bottle where the pinhole model says, with the right
depth, and the AGF1 frame server streams parseable frames only while a client is connected."""

import socket
import time

import mujoco
import numpy as np
import pytest

from aerograsp_sitl.camera import (FrameFormatError, FrameServer, decode_frame, encode_frame,
                                   frame_length, read_frame)
from aerograsp_sitl.world import World


@pytest.fixture(scope="module")
def hovering_world():
    """The vehicle placed (kinematically) 1 m up, the bottle 2 m ahead on the cube."""
    w = World({"camera_width": 212, "camera_height": 120, "camera_pitch_deg": 25.0,
               "depth_noise": False}, seed=0)
    w.data.qpos[2] = 1.0
    mujoco.mj_forward(w.model, w.data)
    yield w
    w.close()


def _project(w, p_ned, intr):
    p_cam, R = w.camera_pose_ned()
    v = R.T @ (np.asarray(p_ned) - p_cam)
    return intr["fx"] * v[0] / v[2] + intr["cx"], intr["fy"] * v[1] / v[2] + intr["cy"], v[2]


def test_intrinsics_are_d435_like():
    w = World({}, seed=0)
    intr = w.intrinsics()
    assert (intr["width"], intr["height"]) == (424, 240)
    assert abs(intr["fx"] - 305.0) < 1.0 and intr["fx"] == intr["fy"]
    hfov = 2 * np.degrees(np.arctan(212 / intr["fx"]))
    assert 68.0 < hfov < 71.0
    w.close()


def test_bottle_is_in_the_rgb_and_depth_where_the_pinhole_model_puts_it(hovering_world):
    w = hovering_world
    rgb, depth, intr = w.render_rgbd()
    assert rgb.shape == (120, 212, 3) and depth.shape == (120, 212) and depth.dtype == np.uint16
    p_bottle, _ = w.bottle_pose()
    centre = p_bottle + np.array([0.0, 0.0, -0.08])  # the label band, 8 cm above the base
    u, v, z = _project(w, centre, intr)
    assert 0 <= u < 212 and 0 <= v < 120
    iu, iv = int(round(u)), int(round(v))
    # depth at the bottle: the camera-z distance to its front surface (3 cm nearer than the axis)
    d_m = depth[iv - 1:iv + 2, iu - 1:iu + 2].astype(float) / 1000.0
    assert np.all(np.abs(d_m - (z - 0.03)) < 0.06), (d_m, z)
    # the red label is there, and the floor a few pixels to the side is not red
    patch = rgb[iv - 1:iv + 2, iu - 1:iu + 2].reshape(-1, 3).astype(int)
    assert np.all(patch[:, 0] > patch[:, 1] + 40), patch
    side = rgb[iv, min(iu + 15, 211)].astype(int)
    assert not side[0] > side[1] + 40
    # and the floor behind is further away than the bottle
    assert depth[iv, min(iu + 15, 211)] > depth[iv, iu] + 300


def test_depth_noise_grows_with_range_like_a_d435():
    w = World({}, seed=0)  # 424x240, depth noise on
    w.data.qpos[2] = 1.0
    mujoco.mj_forward(w.model, w.data)
    _, d1, _ = w.render_rgbd()
    _, d2, _ = w.render_rgbd()
    w.close()
    valid = (d1 > 0) & (d2 > 0)
    z = (d1.astype(float) + d2) / 2000.0
    diff = (d1.astype(float) - d2) / 1000.0
    near = valid & (np.abs(z - 1.5) < 0.2)
    far = valid & (np.abs(z - 4.0) < 0.3)
    sigma_near = diff[near].std() / np.sqrt(2)
    sigma_far = diff[far].std() / np.sqrt(2)
    k = 0.08 / (305.0 * 0.05)
    assert abs(sigma_near - k * 1.5 ** 2) < 0.5 * k * 1.5 ** 2, sigma_near
    assert sigma_far > 4 * sigma_near  # ~z²


def test_frame_codec_round_trip_and_errors():
    rgb = np.random.default_rng(0).integers(0, 255, (4, 6, 3), dtype=np.uint8)
    depth = np.arange(24, dtype=np.uint16).reshape(4, 6) * 100
    intr = {"fx": 305.0, "fy": 305.0, "cx": 3.0, "cy": 2.0, "depth_scale": 0.001}
    buf = encode_frame(7, 123456, rgb, depth, intr)
    assert buf[:4] == b"AGF1"
    header, rgb2, depth2, used = decode_frame(buf + b"extra")
    assert used == len(buf)
    assert header["seq"] == 7 and header["stamp_us"] == 123456 and header["depth_scale"] == 0.001
    assert np.array_equal(rgb, rgb2) and np.array_equal(depth, depth2)
    # every prefix is "incomplete", never an error
    for n in range(len(buf)):
        got = frame_length(buf[:n])
        assert got is None or got[1] > n
    with pytest.raises(FrameFormatError, match="magic"):
        frame_length(b"XXXX" + buf[4:])
    with pytest.raises(FrameFormatError, match="lacks"):
        bad = b'{"seq":1}'
        frame_length(b"AGF1" + len(bad).to_bytes(4, "little") + bad)


def test_frame_server_renders_only_with_a_client_and_streams_frames(hovering_world):
    w = hovering_world
    server = FrameServer(w, port=0, rate_hz=10.0, render_thread=False)
    try:
        assert not server.maybe_render(0.0)  # nobody connected: no render
        assert server.frames_rendered == 0
        sock = socket.create_connection(("127.0.0.1", server.port), timeout=5.0)
        deadline = time.monotonic() + 5.0
        while server.clients == 0:
            assert time.monotonic() < deadline, "client never registered"
            time.sleep(0.01)
        buf = bytearray()
        t = 0.0
        rendered = 0
        for _ in range(25):  # 0.5 s of sim time at the sim loop's cadence
            rendered += server.maybe_render(t)
            t += 0.02
        assert 5 <= rendered <= 6  # 10 Hz
        header, rgb, depth = read_frame(sock, buf)
        assert (header["width"], header["height"]) == (212, 120)
        assert rgb.shape == (120, 212, 3) and depth.shape == (120, 212)
        assert header["fx"] == pytest.approx(w.intrinsics()["fx"])
        assert np.count_nonzero(depth) > 0.5 * depth.size
        sock.close()
    finally:
        server.close()


def test_frame_server_render_thread_streams_without_the_sim_loop(hovering_world):
    w = hovering_world
    with FrameServer(w, port=0, rate_hz=20.0) as server:
        sock = socket.create_connection(("127.0.0.1", server.port), timeout=10.0)
        buf = bytearray()
        stamps = []
        # the world advances (as the sim loop would) while the server renders on its own
        deadline = time.monotonic() + 10.0
        while len(stamps) < 3 and time.monotonic() < deadline:
            w.time_s += 0.05
            sock.settimeout(10.0)
            header, rgb, depth = read_frame(sock, buf)
            stamps.append(header["stamp_us"])
        sock.close()
        assert len(stamps) == 3, server.last_error
        assert stamps == sorted(stamps) and len(set(stamps)) == 3
        assert np.count_nonzero(depth) > 0.5 * depth.size
        assert server.render_errors == 0
