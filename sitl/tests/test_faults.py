"""The fault injectors on real loopback sockets: the relay passes both ways, cuts both ways,
freezes by repeating the last datagram; the garbage sender and the foreign GCS reach a port; the
fault matrix's cells build scenarios that load."""

import socket
import threading
import time

import pytest

from aerograsp_sitl import faults, run_faults
from aerograsp_sitl.scenario import parse_scenario, load_scenario


def _sock():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.5)
    return s


def _recv(s):
    try:
        return s.recvfrom(2048)
    except socket.timeout:
        return None, None


@pytest.fixture
def rig():
    dest = _sock()
    relay = faults.UdpRelay(dest.getsockname()[1])
    src = _sock()
    yield src, relay, dest
    relay.close()
    src.close()
    dest.close()


def test_relay_passes_both_ways(rig):
    src, relay, dest = rig
    src.sendto(b"one", ("127.0.0.1", relay.port))
    data, back_addr = _recv(dest)
    assert data == b"one"
    dest.sendto(b"reply", back_addr)
    assert _recv(src)[0] == b"reply"
    assert relay.counts["forwarded"] == 1 and relay.counts["returned"] == 1


def test_relay_cut_drops_both_ways(rig):
    src, relay, dest = rig
    src.sendto(b"a", ("127.0.0.1", relay.port))
    _, back_addr = _recv(dest)
    relay.mode = "cut"
    src.sendto(b"b", ("127.0.0.1", relay.port))
    dest.sendto(b"r", back_addr)
    assert _recv(dest)[0] is None and _recv(src)[0] is None
    assert relay.counts["dropped"] == 2
    relay.mode = "pass"
    src.sendto(b"c", ("127.0.0.1", relay.port))
    assert _recv(dest)[0] == b"c"


def test_relay_freeze_repeats_the_last_datagram(rig):
    src, relay, dest = rig
    src.sendto(b"pose-1", ("127.0.0.1", relay.port))
    assert _recv(dest)[0] == b"pose-1"
    relay.mode = "freeze"
    for k in (2, 3):
        src.sendto(f"pose-{k}".encode(), ("127.0.0.1", relay.port))
        assert _recv(dest)[0] == b"pose-1", "same content, at the source's rate"
    assert relay.counts["repeated"] == 2


def test_a_window_opens_and_closes_on_time(rig):
    _, relay, _ = rig
    w = faults.relay_window("vio_cut", relay, "cut", 0.05, 0.2)
    w.trigger()
    time.sleep(0.15)
    assert relay.mode == "cut"
    time.sleep(0.25)
    assert relay.mode == "pass"
    r = w.record()
    assert r["kind"] == "vio_cut" and 0.15 < r["stopped_wall"] - r["started_wall"] < 0.35


def test_garbage_and_foreign_frames_reach_the_port():
    dest = _sock()
    port = dest.getsockname()[1]
    for target in (lambda stop: faults.garbage_datagrams(stop, port),
                   lambda stop: faults.foreign_gcs(stop, port, 1)):
        stop = threading.Event()
        out = {}
        th = threading.Thread(target=lambda: out.update(n=target(stop)))
        th.start()
        data, _ = _recv(dest)
        stop.set()
        th.join(timeout=3)
        assert data and out["n"] > 0
    # the foreign GCS is well-formed MAVLink 2 from system 42
    stop = threading.Event()
    th = threading.Thread(target=lambda: faults.foreign_gcs(stop, port, 1))
    th.start()
    data, _ = _recv(dest)
    stop.set()
    th.join(timeout=3)
    assert data[0] == 0xFD and data[5] == 42


def test_every_cell_builds_a_scenario_that_loads(tmp_path):
    cells = run_faults._cells()
    assert len({c.name for c in cells}) == len(cells)
    for c in cells:
        p = tmp_path / f"{c.name}.toml"
        run_faults._prepare(c, p)
        s = load_scenario(p)
        assert s.mission["kind"] in ("hover", "arm-sweep", "grasp"), c.name
    silent = load_scenario(tmp_path / "servo_silent.toml")
    assert silent.arm["silent_servos"] == [2]
    assert load_scenario(tmp_path / "gy53_garbage.toml").arm["gy53_garbage_prob"] == 0.3
    term = load_scenario(tmp_path / "daemon_sigterm.toml")
    assert term.faults["term_daemon_after_hover_s"] == 5.0
    assert load_scenario(tmp_path / "camera_freeze.toml").faults["camera_freezes"] == [(6.0, 4.0)]
    assert load_scenario(tmp_path / "vio_reset.toml").faults["vio_resets"] == [(5.0, 1.0)]
    assert load_scenario(tmp_path / "camera_ghost.toml").faults["camera_ghosts"] == [(4.0, 20.0, 110.0)]
    assert load_scenario(tmp_path / "camera_roll.toml").faults["camera_rolls"] == [(14.0, 1.5, 40.0)]


@pytest.mark.parametrize("key,entry", [
    ("camera_ghosts", [4.0, 20.0]),            # no shift
    ("camera_ghosts", [4.0, 20.0, 0]),         # a ghost on itself
    ("camera_rolls", [4.0, -1.0, 30.0]),       # no duration
    ("camera_rolls", [4.0, 1.0, 200.0]),       # more than a half turn
    ("camera_rolls", [4.0, 1.0, True]),
])
def test_a_bad_frame_edit_window_is_refused_naming_it(key, entry):
    from aerograsp_sitl.scenario import ScenarioError
    data = {"name": "x", "mission": {"kind": "grasp"}, "faults": {key: [entry]}}
    with pytest.raises(ScenarioError, match=f"faults.{key}\\[0\\]"):
        parse_scenario(data, "s.toml")


def test_an_unknown_cell_is_refused_by_name(capsys):
    assert run_faults.main(["--cells", "fc_link_cut_short,nope"]) == 2
    assert "nope" in capsys.readouterr().err


def _odometry(mav, t_us: int, x: float, reset: int) -> bytes:
    from pymavlink.dialects.v20 import common as mavlink
    nan21 = [float("nan")] * 21
    return mav.odometry_encode(t_us, mavlink.MAV_FRAME_LOCAL_FLU, mavlink.MAV_FRAME_LOCAL_FLU,
                               x, 2.0, 1.5, [1.0, 0.0, 0.0, 0.0], 0.1, 0.2, 0.3, 0.0, 0.0, 0.0,
                               nan21, nan21, reset, mavlink.MAV_ESTIMATOR_TYPE_VIO, 100).pack(mav)


def _parse(data: bytes):
    from pymavlink.dialects.v20 import common as mavlink
    msgs = mavlink.MAVLink(None).parse_buffer(data)
    assert msgs and len(msgs) == 1
    return msgs[0]


@pytest.mark.parametrize("flagged", [False, True])
def test_a_vio_jump_moves_every_sample_after_it_and_a_flagged_one_bumps_the_reset_counter(flagged):
    from pymavlink.dialects.v20 import common as mavlink
    dest = _sock()
    jump = faults.VioJump(0.75, flagged=flagged)
    relay = faults.UdpRelay(dest.getsockname()[1], transform=jump)
    src = _sock()
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=197)
    try:
        src.sendto(_odometry(mav, 1000, 1.0, 3), ("127.0.0.1", relay.port))
        before = _parse(_recv(dest)[0])
        assert (before.x, before.reset_counter) == (1.0, 3)
        jump.jump()
        for k in range(2):
            src.sendto(_odometry(mav, 2000 + k, 1.0, 3), ("127.0.0.1", relay.port))
            m = _parse(_recv(dest)[0])  # a valid frame: its CRC was recomputed
            assert m.x == pytest.approx(1.75) and (m.y, m.z) == pytest.approx((2.0, 1.5))
            assert (m.vx, m.vy, m.vz) == pytest.approx((0.1, 0.2, 0.3)) and m.time_usec == 2000 + k
            assert m.reset_counter == (4 if flagged else 3)
            assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 197)
        src.sendto(b"not mavlink", ("127.0.0.1", relay.port))
        assert _recv(dest)[0] == b"not mavlink"  # passed on as it came
        assert jump.changed == 2
    finally:
        relay.close()
        src.close()
        dest.close()


FRAME_INTR = {"fx": 300.0, "fy": 300.0, "cx": 8.0, "cy": 4.0}


@pytest.fixture
def frame_rig():
    """A frame server socket, a FrameRelay to it, and both ends connected: (relay, client, conn)."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    relay = faults.FrameRelay(server.getsockname()[1])
    client = socket.create_connection(("127.0.0.1", relay.port), timeout=5)
    conn, _ = server.accept()
    try:
        yield relay, client, conn
    finally:
        client.close()
        conn.close()
        relay.close()
        server.close()


def test_the_frame_relay_repeats_the_last_frame_while_frozen(frame_rig):
    import numpy as np
    from aerograsp_sitl.camera import encode_frame, read_frame
    relay, client, conn = frame_rig
    intr = FRAME_INTR
    rgb, depth = np.zeros((8, 16, 3), np.uint8), np.zeros((8, 16), np.uint16)
    buf = bytearray()
    conn.sendall(encode_frame(1, 1000, rgb, depth, intr))
    assert read_frame(client, buf)[0]["seq"] == 1
    relay.mode = "freeze"
    conn.sendall(encode_frame(2, 2000, rgb, depth, intr))
    h = read_frame(client, buf)[0]
    assert (h["seq"], h["stamp_us"]) == (1, 1000)  # frame 1 again, in frame 2's place
    relay.mode = "pass"
    conn.sendall(encode_frame(3, 3000, rgb, depth, intr))
    assert read_frame(client, buf)[0]["seq"] == 3
    assert relay.counts == {"forwarded": 2, "repeated": 1, "edited": 0, "connections": 1}


def test_a_ghost_shows_what_stands_on_the_floor_a_second_time_and_leaves_the_floor_alone():
    import numpy as np
    from aerograsp_sitl import frame_edits
    h, w = 20, 60
    depth = np.full((h, w), 2000, np.uint16)          # the floor, 2 m
    depth[:, 40:42] = 2010                            # the floor a little farther: no ghost of it
    rgb = np.full((h, w, 3), 90, np.uint8)
    depth[8:14, 10:14] = 1000                         # a bottle, 1 m, red
    rgb[8:14, 10:14] = (200, 0, 0)
    depth[0, 0] = 0                                   # no depth here: never a ghost source
    out_rgb, out_d = frame_edits.ghost(rgb, depth, 25)
    assert (out_d[8:14, 35:39] == 1000).all() and (out_rgb[8:14, 35:39] == (200, 0, 0)).all()
    assert (out_d[8:14, 10:14] == 1000).all()         # the real one stays
    assert out_d[0, 25] == 2000 and out_d[5, 40] == 2010  # floor over floor: the frame's own
    keep = np.ones((h, w), bool)
    keep[8:14, 35:39] = False
    assert (out_d[keep] == depth[keep]).all() and (out_rgb[keep] == rgb[keep]).all()
    left_d = frame_edits.ghost(rgb, depth, -8)[1]
    assert (left_d[8:14, 2:6] == 1000).all()
    with pytest.raises(ValueError, match="rgb is"):
        frame_edits.ghost(rgb[:, :10], depth, 5)


def test_a_roll_turns_the_frame_about_the_principal_point():
    import numpy as np
    from aerograsp_sitl import frame_edits
    h, w = 41, 61
    cx, cy = 30.0, 20.0
    depth = np.zeros((h, w), np.uint16)
    rgb = np.zeros((h, w, 3), np.uint8)
    depth[20, 30:41] = 1500                           # a bar from the centre along +x (right)
    rgb[20, 30:41] = 255
    out_rgb, out_d = frame_edits.roll(rgb, depth, 90.0, cx, cy)
    # +90°: clockwise on the screen, so +x (right) turns to +y (down)
    assert (out_d[20:31, 30] == 1500).all() and (out_rgb[20:31, 30] == 255).all()
    assert out_d[20, 35] == 0 and out_d[15, 30] == 0
    back = frame_edits.roll(out_rgb, out_d, -90.0, cx, cy)[1]
    assert (back == depth).all()
    same = frame_edits.roll(rgb, depth, 0.0, cx, cy)
    assert (same[1] == depth).all() and (same[0] == rgb).all()
    # what comes from outside the frame has no depth
    full = np.full((h, w), 1000, np.uint16)
    turned = frame_edits.roll(np.zeros((h, w, 3), np.uint8), full, 45.0, cx, cy)[1]
    assert turned[0, 0] == 0 and turned[20, 30] == 1000


def test_the_frame_relay_edits_each_frame_in_an_edit_window_and_keeps_seq_and_stamp(frame_rig):
    import numpy as np
    from aerograsp_sitl.camera import encode_frame, read_frame
    relay, client, conn = frame_rig
    intr = FRAME_INTR
    window = faults.relay_window("camera_ghost", relay, "edit", 0.0, 0.3, edit=faults.ghost_edit(4))
    try:
        rgb, depth = np.zeros((8, 16, 3), np.uint8), np.full((8, 16), 2000, np.uint16)
        depth[2:4, 2:4] = 900
        buf = bytearray()
        window.trigger()
        time.sleep(0.1)
        conn.sendall(encode_frame(7, 7000, rgb, depth, intr))
        h, _, d = read_frame(client, buf)
        assert (h["seq"], h["stamp_us"], h["fx"]) == (7, 7000, 300.0)
        assert (d[2:4, 6:8] == 900).all() and (d[2:4, 2:4] == 900).all()
        time.sleep(0.4)                                # the window has closed
        conn.sendall(encode_frame(8, 8000, rgb, depth, intr))
        h, _, d = read_frame(client, buf)
        assert h["seq"] == 8 and (d == depth).all()
        assert relay.counts == {"forwarded": 1, "repeated": 0, "edited": 1, "connections": 1}
    finally:
        window.cancel()


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("how", ["SIGKILL", "SIGTERM"])
def test_a_killed_harness_takes_its_processes_with_it(how):
    """A batch stopped with kill left its daemon running (2026-12-21): every process the harness
    starts gets SIGTERM when the harness dies, and a SIGTERMed run-* exits through its teardown."""
    import signal
    import subprocess
    import sys
    code = ("import sys, time\n"
            "from aerograsp_sitl import harness\n"
            "harness.exit_on_sigterm()\n"
            "child = harness.spawn([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
            "try:\n"
            "    print(child.pid, flush=True)\n"  # in the try: the signal may come at once
            "    time.sleep(60)\n"
            "finally:\n"
            "    print('teardown', flush=True)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.send_signal(getattr(signal, how))
    rest = parent.communicate(timeout=10)[0]
    if how == "SIGTERM":
        assert "teardown" in rest and parent.returncode == 128 + signal.SIGTERM
    deadline = time.monotonic() + 5
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child), f"the harness's child {child} outlived it"
