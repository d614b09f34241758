"""Scenario files: the shipped ones load, and bad ones fail with the key named."""

from pathlib import Path

import pytest

from aerograsp_sitl.scenario import MISSION_KINDS, ScenarioError, load_scenario, parse_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_scenarios_load(path):
    s = load_scenario(path)
    assert s.mission["kind"] in MISSION_KINDS


def test_the_arm_sweep_scenarios_enable_the_arm_on_both_sides():
    for name, dcs in (("arm-sweep.toml", True), ("arm-sweep-nodcs.toml", False)):
        s = load_scenario(SCENARIOS / name)
        assert s.mission["kind"] == "arm-sweep" and s.arm["enabled"]
        assert s.daemon["arm"] == {"enabled": True, "dcs": dcs}


def test_the_grasp_scenarios_load_and_build_their_world():
    """Their world: the bottle on the cube (taped when tilted) and the drop bin on the drop zone
    (sitl/run-scenario flies them on real PX4)."""
    from aerograsp_sitl.world import World

    for name, tilt in (("grasp-vertical.toml", 0.0), ("grasp-45.toml", 45.0)):
        s = load_scenario(SCENARIOS / name)
        assert s.mission["kind"] == "grasp" and s.arm["enabled"] and s.daemon["arm"]["enabled"]
        assert s.vehicle["bottle_tilt_deg"] == tilt and s.drop_zone == ([-0.44, 0.83], 0.3)
        w = World(s.vehicle, s.seed)
        assert w.tape_active == (tilt != 0.0)
        assert w.drop_bin and w.model.geom("drop_bin_tray").id >= 0
        w.close()


def test_hover_scenario_values():
    s = load_scenario(SCENARIOS / "hover.toml")
    assert s.mission["takeoff_alt_m"] == 1.5 and s.mission["hover_s"] == 20.0
    assert s.autopilot == "px4"
    # the airframe file has EKF2's settings; a scenario carries only its overrides
    assert "EKF2_HGT_REF" not in s.params
    assert s.vio["frame_yaw_deg"] == 30.0 and s.vio["frame_origin_ned_m"] == [2.0, 0.5, 0.0]


def test_the_stand_in_boots_its_airframe_under_the_scenario():
    from aerograsp_sitl.scenario import AIRFRAME_PARAMS

    assert AIRFRAME_PARAMS["EKF2_EV_CTRL"] == 15 and AIRFRAME_PARAMS["EKF2_HGT_REF"] == 3
    s = parse_scenario({"autopilot": "standin", "mission": {"kind": "hover"}, "params": {"COM_OBL_RC_ACT": 5}}, "x.toml")
    assert s.params == {"COM_OBL_RC_ACT": 5}


def test_px4_parameters_keep_their_integer_type():
    s = parse_scenario({"mission": {"kind": "hover"}, "params": {"EKF2_EV_CTRL": 11, "EKF2_EVP_NOISE": 0.05}}, "x.toml")
    assert s.params == {"EKF2_EV_CTRL": 11, "EKF2_EVP_NOISE": 0.05}
    assert isinstance(s.params["EKF2_EV_CTRL"], int)


@pytest.mark.parametrize("data, needle", [
    ({}, "[mission]"),
    ({"mission": {}}, "mission.kind"),
    ({"mission": {"kind": "loop"}}, "mission.kind"),
    ({"mission": {"kind": "hover", "hover_s": "long"}}, "mission.hover_s"),
    ({"mission": {"kind": "hover", "hover_z": 1}}, "mission.hover_z"),
    ({"mission": {"kind": "hover"}, "vio": {"latency_ms": -1}}, "vio.latency_ms"),
    ({"autopilot": "standin", "mission": {"kind": "hover"}, "params": {"EKF2_NOPE": 1}}, "params.EKF2_NOPE"),
    ({"mission": {"kind": "hover"}, "params": {"ekf2-nope": 1}}, "params.ekf2-nope"),
    ({"mission": {"kind": "hover"}, "params": {"EKF2_EV_CTRL": "all"}}, "params.EKF2_EV_CTRL"),
    ({"autopilot": "ardupilot", "mission": {"kind": "hover"}}, "'autopilot'"),
    ({"mission": {"kind": "hover"}, "vio": {"frame_origin_ned_m": [1, 2]}}, "vio.frame_origin_ned_m"),
    ({"mission": {"kind": "hover"}, "vio": {"jitter_ms": -5}}, "vio.jitter_ms"),
    ({"mission": {"kind": "hover"}, "vio": {"outlier_prob": 2}}, "vio.outlier_prob"),
    ({"mission": {"kind": "hover"}, "daemon": {"offboard": 1}}, "daemon.offboard"),
    ({"mission": {"kind": "hover"}, "faults": {"vio_dropouts": [[1]]}}, "faults.vio_dropouts[0]"),
    ({"mission": {"kind": "hover"}, "target": {"p_ned_m": [1, 2]}}, "target.p_ned_m"),
    ({"mission": {"kind": "hover"}, "sed": 1}, "'sed'"),
])
def test_bad_scenarios_name_the_key(data, needle):
    with pytest.raises(ScenarioError, match=None) as e:
        parse_scenario(data, "x.toml")
    assert needle in str(e.value) and "x.toml" in str(e.value)


def test_not_toml_names_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("mission = [\n")
    with pytest.raises(ScenarioError, match="bad.toml: not valid TOML"):
        load_scenario(p)


def test_faults_parse_and_block_vio_in_the_window():
    s = parse_scenario({"mission": {"kind": "hover"},
                        "faults": {"vio_dropouts": [[2.0, 3.0]], "kill_daemon_after_hover_s": 5}}, "f.toml")
    assert s.faults["kill_daemon_after_hover_s"] == 5.0
    assert not s.vio_blocked(1.9) and s.vio_blocked(2.0) and s.vio_blocked(4.9) and not s.vio_blocked(5.0)


def test_timed_fault_windows_parse_and_bad_ones_name_the_key():
    s = parse_scenario({"mission": {"kind": "hover"},
                        "faults": {"fc_link_cuts": [[5, 0.5]], "vio_freezes": [[1.0, 3]],
                                   "term_daemon_after_hover_s": 4}}, "f.toml")
    assert s.faults["fc_link_cuts"] == [(5.0, 0.5)] and s.faults["vio_freezes"] == [(1.0, 3.0)]
    assert s.faults["vio_cuts"] == [] and s.faults["term_daemon_after_hover_s"] == 4.0
    for bad in ([[5.0]], [[-1.0, 2.0]], [[1.0, 0.0]], [["a", 1.0]], [[True, 1.0]]):
        with pytest.raises(ScenarioError, match=r"f.toml: key 'faults.mavlink_garbage\[0\]'"):
            parse_scenario({"mission": {"kind": "hover"}, "faults": {"mavlink_garbage": bad}}, "f.toml")
    with pytest.raises(ScenarioError, match="faults"):
        parse_scenario({"mission": {"kind": "hover"}, "faults": {"vio_cut": [[1.0, 1.0]]}}, "f.toml")


def test_px4_restarts_parse_and_bad_ones_name_the_key():
    s = parse_scenario({"mission": {"kind": "hover"}, "faults": {"px4_restarts": [[6, 3.0]]}}, "f.toml")
    assert s.faults["px4_restarts"] == [(6.0, 3.0)]
    assert parse_scenario({"mission": {"kind": "hover"}}, "f.toml").faults["px4_restarts"] == []
    for bad in ([[5.0]], [[-1.0, 2.0]], [[1.0, 0.0]], [[1.0, 61.0]], [["a", 1.0]], [[True, 1.0]]):
        with pytest.raises(ScenarioError, match=r"f.toml: key 'faults.px4_restarts\[0\]'"):
            parse_scenario({"mission": {"kind": "hover"}, "faults": {"px4_restarts": bad}}, "f.toml")
    # the stand-in autopilot lives inside the simulator: nothing to cut the power of
    with pytest.raises(ScenarioError, match=r"px4_restarts' needs autopilot"):
        parse_scenario({"autopilot": "standin", "mission": {"kind": "hover"},
                        "faults": {"px4_restarts": [[1.0, 1.0]]}}, "f.toml")
