"""Fixtures for the sitl tests: the autopilot under test (the stand-in, or a real PX4 SITL given with
`--autopilot udp:HOST:PORT`), a pymavlink peer that plays the companion, and the VIO forwarder.

With the stand-in, one simulator process serves the whole session (on OS-assigned ports, logs under
pytest's tmp dir); tests that change state put it back (disarm, mode, parameters). Tests marked
`standin_only` need the stand-in (a fresh process, or its internals) and are skipped against a real
PX4. The end-to-end tests fly real PX4 SITL (built by scripts/build-px4) and need the release daemon
(`target/release/aerograsp`, or $AEROGRASP_BIN); they fail, naming what is missing, without them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

SITL_DIR = Path(__file__).resolve().parent.parent
if str(SITL_DIR) not in sys.path:
    sys.path.insert(0, str(SITL_DIR))

from aerograsp_sitl import harness  # noqa: E402
from aerograsp_sitl.px4.link import parse_udp_address  # noqa: E402


def pytest_addoption(parser):
    parser.addoption("--autopilot", default=None,
                     help="run the wire tests against this autopilot (udp:HOST:PORT, e.g. a real PX4 SITL "
                          "on udp:127.0.0.1:14580) instead of the stand-in")
    parser.addoption("--autopilot-bind", type=int, default=14540,
                     help="local UDP port for the peer with --autopilot (PX4 sends to 14540)")


def pytest_configure(config):
    config.addinivalue_line("markers", "standin_only: needs the simulator stand-in, not a real PX4")
    config.addinivalue_line("markers", "e2e: end to end with the daemon binary")
    config.addinivalue_line("markers", "px4: real PX4 SITL firmware in the loop")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--autopilot"):
        skip = pytest.mark.skip(reason="needs the stand-in (ran with --autopilot)")
        for item in items:
            if "standin_only" in item.keywords:
                item.add_marker(skip)


class Target:
    """The autopilot the tests talk to."""

    def __init__(self, address, sim=None, standin=True):
        self.address = address
        self.sim = sim
        self.standin = standin


@pytest.fixture(scope="session")
def target(request, tmp_path_factory):
    addr = request.config.getoption("--autopilot")
    if addr:
        yield Target(parse_udp_address(addr), standin=False)
        return
    log_dir = tmp_path_factory.mktemp("sim")
    # The wire tests' fast peer is the stand-in (one process for the session, its internals
    # inspectable); real PX4 SITL flies the end-to-end tests and test_px4_sitl.py.
    with harness.SimProcess(log_dir, truth_log=True, autopilot="standin") as sim:
        yield Target(sim.listen, sim=sim)
    # the simulator's own account (real-time factor, lost time) for whoever reads a failure
    print(f"\nsession simulator: {sim.stats} (logs in {log_dir})")


@pytest.fixture(scope="session")
def peer(request, target):
    bind = target.sim.mavlink_remote_port if target.standin else request.config.getoption("--autopilot-bind")
    p = harness.MavPeer(target.address, bind_port=bind)
    # the first packet makes us the autopilot's partner
    p.send(p.mav.heartbeat_encode(18, 8, 0, 0, 4))
    assert p.wait("HEARTBEAT", timeout_s=5.0) is not None, "autopilot: no HEARTBEAT within 5 s"
    yield p
    p.close()


@pytest.fixture(scope="session")
def vio(target, peer):
    """Forwards the stand-in's VIO to the autopilot (with a real PX4, its own sim provides a position)."""
    if not target.standin:
        yield None
        return
    f = harness.VioForwarder(peer, target.sim.vio_port)
    yield f
    f.close()


@pytest.fixture
def restore(peer):
    """Disarm (forced) and put the mode and changed parameters back after a test."""
    changed: dict[str, tuple[float, int]] = {}

    def remember(name: str):
        msg = peer_read_param(peer, name)
        assert msg is not None, f"param {name}: no PARAM_VALUE"
        changed.setdefault(name, (msg.param_value, msg.param_type))

    yield remember
    peer.setpoint = None
    peer.command(400, (0, 21196))
    peer.command(176, (1, 3, 0))
    for name, (wire_value, ptype) in changed.items():
        peer.send(peer.mav.param_set_encode(1, 1, name.encode(), wire_value, ptype))
        peer.wait("PARAM_VALUE", lambda m: m.param_id == name, 2.0)


def peer_read_param(peer, name: str, timeout_s: float = 2.0):
    for _ in range(2):
        t0 = peer.mark()
        peer.send(peer.mav.param_request_read_encode(1, 1, name.encode(), -1))
        m = peer.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout_s, since=t0)
        if m is not None:
            return m
    return None


def daemon_binary() -> Path:
    import os

    return Path(os.environ.get("AEROGRASP_BIN", harness.DEFAULT_DAEMON))


@pytest.fixture
def daemon_bin():
    b = daemon_binary()
    if not b.exists():
        # a test that cannot run its real peer fails: scripts/test builds the binary first
        pytest.fail(f"daemon binary {b} not built (cargo build --release, or scripts/setup)")
    return b


@pytest.fixture
def px4_bin():
    from aerograsp_sitl.px4_sitl import Px4Error, px4_binary

    try:
        return px4_binary()
    except Px4Error as e:
        pytest.fail(str(e))
