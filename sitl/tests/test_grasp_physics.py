"""Grasp physics on truth, and the judge's grasp figures: the MuJoCo world stepped from Python with
the stand-in's controller flying the vehicle (no PX4, no daemon).

What it guards (world.py's module doc has the model): the bottle is held only by the contact and
friction of the closed fingers; a tilted bottle's tape peels only under a pull-off, never on finger
contact; a misaligned or early close knocks the bottle instead of holding it; an open gripper
drops it; a bottle dropped over the drop bin stays in it, through the outwash of the vehicle
flying off, and is judged in the zone. And ``run_scenario.grasp_figures`` (grasped, theta_err_deg,
target_pos_err_cm, dropped_in_zone, mission_time_s) on a synthetic truth log.

Each flight: 0.8 m north at 1.2 m, the arm out at shoulder 0.6 rad (link 2 pitched 34° down), the
DCS slider compensating, then the open gripper is flown in along its approach axis (link 2), so a
bottle whose axis lies in the fingers' plane enters between the fingers without touching them
(flying in along body x instead sweeps the fingers sideways across a tilted bottle), then close,
lift 0.6 m; and the same at the daemon's own grasp pose (link 2 63° down). About 15 simulated
seconds, 3-6 s of wall time on the CI machine. A drop: 20
simulated seconds, about 3 s of wall time.
"""

import math

import mujoco
import numpy as np
import pytest

from aerograsp_sitl.controller import ControlState, MulticopterController, TrajectorySetpoint
from aerograsp_sitl.run_scenario import axis_error_deg, grasp_figures, judge
from aerograsp_sitl.scenario import ScenarioError, parse_scenario
from aerograsp_sitl.world import (ARM_L1_M, ARM_L2_M, TAPE_PEEL_N, World, WorldError, enu_to_ned,
                                   ned_to_enu, q_frd_ned_to_flu_enu, quat_from_yaw_ned, quat_mul)
from vehicle_helpers import dcs_slider_for

SHOULDER_RAD = 0.6
BACK_M = 0.15  # the pre-grasp point: this far back along the approach axis
LIFT_M = 0.6
CLOSE_S = 0.256  # the gripper servo's 400 units (96°) at 375 °/s


class Flight:
    """The world, the controller and the arm pose of one grasp flight."""

    def __init__(self, tilt_deg: float, seed: int = 0, pose=(SHOULDER_RAD, 0.0), **vehicle):
        self.w = World({"target_pos_m": [2.0, 0.0], "bottle_tilt_deg": tilt_deg, **vehicle}, seed=seed)
        self.ctrl = MulticopterController()
        self.cmd = np.zeros(6)
        self.pose = pose
        self.slider = dcs_slider_for(self.w, *pose)
        self.rows: list | None = None  # a list: truth rows ({"t", "grasp"}) at the truth log's 50 Hz

    def fly(self, p_ned, seconds: float) -> None:
        w = self.w
        sp = TrajectorySetpoint(pos_ned=np.asarray(p_ned, float), yaw_rad=0.0)
        for k in range(int(round(seconds / w.dt_s))):
            if k % 2 == 0:
                t = w.truth()
                self.cmd = self.ctrl.update(0.004, ControlState(t.p_ned, t.v_ned, t.q_body_to_ned, t.omega_frd),
                                            sp, True, False)
            w.step(self.cmd)
            assert not w.crashed, w.crash_reason
            if self.rows is not None and w._steps % 10 == 0:
                self.rows.append({"t": round(w.time_s, 3), "grasp": w.grasp_state()})

    def arm(self, wrist_rad: float, gripper_open: float) -> None:
        self.w.set_arm_targets(*self.pose, wrist_rad, gripper_open, self.slider)

    def close(self, wrist_rad: float, hold_at) -> None:
        """Close the gripper as the servo bus does: the target runs at the LX-15D's 375 °/s over
        the gripper's 400 units (96°), so open to closed takes CLOSE_S."""
        n = 25
        for i in range(1, n + 1):
            self.arm(wrist_rad, 1.0 - i / n)
            self.fly(hold_at, CLOSE_S / n)

    def theta_err_deg(self) -> float:
        g = self.w.grasp_state()
        return axis_error_deg(g["bottle_axis"], g["grip_approach"], g["grip_axis"])


def aligned_wrist_rad(w: World, pose=(SHOULDER_RAD, 0.0)) -> float:
    """The wrist angle that puts the bottle's axis in the fingers' plane at the flight's arm pose
    (link 2 pitched down, so for a tilted bottle it is not the tilt itself), found on a scratch
    copy of the world's state."""
    m = w.model
    d = mujoco.MjData(m)
    d.qpos[:] = w.data.qpos
    adr = {n: m.jnt_qposadr[m.joint(n).id] for n in ("shoulder", "elbow", "wrist")}
    d.qpos[adr["shoulder"]], d.qpos[adr["elbow"]] = pose
    grip = m.body("gripper").id
    axis = w.bottle_axis_ned()
    best = None
    for wr in np.radians(np.arange(-89.0, 89.01, 0.25)):
        d.qpos[adr["wrist"]] = wr
        mujoco.mj_kinematics(m, d)
        R = d.xmat[grip].reshape(3, 3)
        err = axis_error_deg(axis, enu_to_ned(R[:, 0]), enu_to_ned(R[:, 2]))
        if best is None or err < best[0]:
            best = (err, float(wr))
    return best[1]


def grasp_flight(tilt_deg: float, wrist_off_deg: float = 0.0, early: bool = False, lift: bool = True,
                 hold_s: float = 1.5, pose=(SHOULDER_RAD, 0.0),
                 seat_per_cos_m: float = 0.0) -> tuple[Flight, dict]:
    """Fly one grasp with the arm at ``pose`` (shoulder, elbow); returns the flight and its
    figures (at the close, after the hold, after the lift). ``seat_per_cos_m``: the bottle's
    centre goes that far past the grasp point along the approach, times |cos| of its axis's
    angle to the approach (the daemon's seat)."""
    f = Flight(tilt_deg, pose=pose)
    w = f.w
    wrist = aligned_wrist_rad(w, pose) + math.radians(wrist_off_deg)
    f.fly([0.8, 0.0, -1.2], 3.0)
    f.arm(wrist, 1.0)
    if early:
        f.close(wrist, [0.8, 0.0, -1.2])
    f.fly([0.8, 0.0, -1.2], 3.0)
    centre = w.bottle_centre_ned()
    grasp_offset = enu_to_ned(w.data.site_xpos[w.model.site("grasp").id]) - w.truth().p_ned
    approach = w.gripper_axes_ned()[0]
    seat_m = seat_per_cos_m * abs(float(np.dot(approach, w.bottle_axis_ned())))
    at = centre - grasp_offset - seat_m * approach  # the grasp point on the bottle's centre, less the seat
    f.fly(at - BACK_M * approach - [0.25, 0.0, 0.0], 3.0)
    f.fly(at - BACK_M * approach, 2.0)
    n = 40
    palm = False
    for i in range(1, n + 1):  # in along the approach axis at 7.5 cm/s
        f.fly(at - BACK_M * (1.0 - i / n) * approach, 2.0 / n)
        palm |= palm_touches(w)
    f.fly(at, 1.0)
    palm |= palm_touches(w)
    out = {"theta_err_deg": f.theta_err_deg(), "taped_before_close": w.tape_active,
           "palm_touched": palm, "pushed_m": float(np.linalg.norm(w.bottle_centre_ned() - centre))}
    f.close(wrist, at)
    f.fly(at, hold_s)
    g = w.grasp_state()
    out.update(closed_fingers=g["fingers"], taped_after_close=w.tape_active, tape_peak_n=w.tape_peak_n,
               open_after_close=g["grip_open"])
    if lift:
        f.fly(at - [0.0, 0.0, LIFT_M], 3.5)
        out.update(held=w.bottle_held(), bottle_z=float(w.bottle_centre_ned()[2]),
                   cube_z=float(w.cube_pose()[0][2]), peeled_at_s=w.tape_peeled_at_s, at=at)
    return f, out


def palm_touches(w: World) -> bool:
    """Whether the gripper's palm or the wrist servo touches the bottle."""
    m, d = w.model, w.data
    parts = {m.geom("palm").id, m.geom("wrist_servo").id}
    bottle = m.body("bottle").id
    for i in range(d.ncon):
        g1, g2 = int(d.contact[i].geom[0]), int(d.contact[i].geom[1])
        if ({g1, g2} & parts) and bottle in (m.geom_bodyid[g1], m.geom_bodyid[g2]):
            return True
    return False


def finger_normal_forces_n(w: World) -> float:
    """Sum of the fingers' normal contact forces on the bottle (N)."""
    m, d = w.model, w.data
    fingers = {m.geom("finger_l").id, m.geom("finger_r").id}
    bottle = m.body("bottle").id
    total = 0.0
    f6 = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = int(c.geom[0]), int(c.geom[1])
        if ({g1, g2} & fingers) and bottle in (m.geom_bodyid[g1], m.geom_bodyid[g2]):
            mujoco.mj_contactForce(m, d, i, f6)
            total += abs(f6[0])
    return total


# --------------------------------------------------------------------------------------- physics

def test_an_aligned_close_lifts_the_upright_bottle_by_friction_alone():
    f, r = grasp_flight(0.0)
    w = f.w
    assert r["theta_err_deg"] < 2.0
    assert not r["taped_before_close"]  # an upright bottle just stands on the cube
    assert r["closed_fingers"] == 3 and 0.55 < r["open_after_close"] < 0.66  # stopped by the 6.5 cm bottle
    assert r["held"], w.grasp_state()
    assert r["bottle_z"] < -0.7  # from 0.2 m up to 0.8 m: lifted with the vehicle
    assert abs(r["cube_z"] + 0.05) < 0.01  # the cube stayed
    # the hold's margin: friction the squeeze can give against the bottle's weight
    mu = 0.4  # PLA fingers on PET, uam.xml
    n = finger_normal_forces_n(w)
    weight = 0.02 * 9.80665
    print(f"\nupright: theta_err {r['theta_err_deg']:.1f} deg, finger normal force {n:.1f} N, "
          f"friction {mu * n:.1f} N against {weight:.2f} N of weight ({mu * n / weight:.0f}x)")
    assert mu * n > 10 * weight


def test_an_aligned_close_lifts_the_45_deg_bottle_and_the_lift_peels_the_tape():
    f, r = grasp_flight(45.0)
    w = f.w
    assert r["theta_err_deg"] < 2.0
    assert r["taped_before_close"] and r["taped_after_close"]  # closing on it did not peel it
    assert r["closed_fingers"] == 3
    assert r["peeled_at_s"] is not None and not w.tape_active
    assert r["held"], w.grasp_state()
    assert r["bottle_z"] < -0.6
    assert abs(r["cube_z"] + 0.05) < 0.01  # the tape let go of the cube: it stayed
    print(f"\n45 deg: theta_err {r['theta_err_deg']:.1f} deg, tape peak {w.tape_peak_n:.2f} N, "
          f"peeled at {r['peeled_at_s']:.2f} s")


def mission_grasp_pose() -> tuple[float, float]:
    """The daemon's grasp pose: config.toml's grasp_point_m (0.32, 0.18) by the downward-elbow IK
    (link 2 63° down, steeper than the flights above)."""
    l1, l2, x, y = ARM_L1_M, ARM_L2_M, 0.32, 0.18
    elbow = math.acos((x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2))
    return math.atan2(y, x) - math.atan2(l2 * math.sin(elbow), l1 + l2 * math.cos(elbow)), elbow


# src/mission/grasp_geometry.rs SEAT_PER_COS_M: the daemon seats the bottle's axis this far past
# the grasp point along the approach per unit of |cos| of the axis's angle to it
SEAT_PER_COS_M = 0.02


@pytest.mark.parametrize("tilt_deg", [0.0, 30.0, 45.0, 60.0, 75.0])
def test_at_the_missions_grasp_pose_the_seated_bottle_clears_the_palm_and_is_lifted(tilt_deg):
    """The pose the daemon grasps at, upright to nearly lying, the bottle seated as the daemon
    seats it: in between the open fingers along link 2 without the palm touching it, and the
    close lifts it (the taped ones peel). Measured around the seat (flights like these): at 1.5
    cm every tilt here is lifted; at 2.5 cm the 60° bottle slips off the fingertips, at 3-4 cm
    the 30° and 45° ones too; unseated the palm hits the upright one (below)."""
    f, r = grasp_flight(tilt_deg, pose=mission_grasp_pose(), seat_per_cos_m=SEAT_PER_COS_M)
    assert r["theta_err_deg"] < 3.0
    assert not r["palm_touched"], r
    assert r["pushed_m"] < 0.01, r
    assert r["closed_fingers"] == 3
    assert r["held"], f.w.grasp_state()
    assert r["bottle_z"] < -0.6


def test_at_the_missions_grasp_pose_the_palm_hits_an_upright_bottle_put_on_the_grasp_point():
    """Why the daemon seats it: link 2's 63° approach meets an upright axis at 27°, and with the
    axis on the grasp point (4.3 cm out from the palm) the palm runs into the bottle's shoulder."""
    f, r = grasp_flight(0.0, pose=mission_grasp_pose(), lift=False)
    assert r["palm_touched"], r


def test_finger_contact_alone_does_not_peel_the_tape():
    """Closed on the taped 45° bottle and squeezing it for 3 s under the rotors' downwash: the
    tape holds (its tension stays under the peel force)."""
    f, r = grasp_flight(45.0, lift=False, hold_s=3.0)
    assert r["closed_fingers"] == 3
    assert r["taped_after_close"] and f.w.tape_active
    assert r["tape_peak_n"] < TAPE_PEEL_N
    assert f.w.bottle_contacts()[0] == 3 and not f.w.bottle_held()  # touched, but the tape has it


@pytest.mark.parametrize("tilt_deg, wrist_off_deg", [(0.0, 45.0), (0.0, -45.0), (45.0, -45.0)],
                         ids=["upright+45", "upright-45", "taped45-45"])
def test_a_45_deg_misaligned_close_does_not_hold_the_bottle(tilt_deg, wrist_off_deg):
    """The wrist 45° off the bottle's axis: the bottle is wider across the jaw (13 cm within the
    fingers' 4 cm) than its 10 cm opening, so the open fingers already touch it at their edges.
    Closing, they pinch it at points: the free upright bottle squirts out and falls over, the
    taped one keeps its angle and the fingers slip off it on the lift. (Up to ~38° off, measured,
    the squeeze turns the bottle into the jaw and lifts it crooked: sitl/README.md.)"""
    f, r = grasp_flight(tilt_deg, wrist_off_deg=wrist_off_deg)
    g = f.w.grasp_state()
    print(f"\nmisaligned {wrist_off_deg:+.0f} deg on the {tilt_deg:.0f} deg bottle: theta_err "
          f"{r['theta_err_deg']:.1f} deg; after the lift fingers {g['fingers']}, bottle centre z "
          f"{r['bottle_z']:.3f} m, axis {g['bottle_axis']}, taped {g['taped']}")
    assert r["theta_err_deg"] > 40.0
    assert not r["held"] and g["fingers"] == 0
    assert r["bottle_z"] > -0.3  # not lifted: on the cube or the floor


def test_an_early_close_does_not_hold_the_bottle():
    """Closed at the pre-grasp point (fingers short of the bottle), then flown in and lifted: the
    closed fingers push the bottle off the cube, and nothing comes up."""
    f, r = grasp_flight(0.0, early=True)
    g = f.w.grasp_state()
    assert not r["held"] and g["fingers"] == 0
    assert r["bottle_z"] > -0.1 and abs(g["bottle_axis"][2]) < 0.7  # knocked over, off the cube


def test_opening_the_gripper_drops_the_bottle():
    f, r = grasp_flight(0.0)
    w = f.w
    assert r["held"]
    f.arm(aligned_wrist_rad(w), 1.0)
    f.fly(r["at"] - [0.0, 0.0, LIFT_M], 2.0)
    g = w.grasp_state()
    assert not w.bottle_held() and g["fingers"] == 0
    assert g["on_floor"] or g["on_cube"]
    assert w.bottle_centre_ned()[2] > -0.25  # fell from 0.8 m


# -------------------------------------------------------------------------------------- drop bin

ZONE_NED_M = [-0.44, 0.83]  # the grasp scenarios' drop zone (world NED), radius 0.3 m
RELEASE_ALT_M = 1.28  # where the first real-PX4 grasp flights hovered to release


def drop_flight(tilt_deg: float, offset_m, drop_bin: bool = True) -> tuple[Flight, list]:
    """The grasp mission's release and return, with the bottle set free instead of carried there:
    the vehicle flies from home to hover over the drop zone at RELEASE_ALT_M, the bottle (tilted
    about north, its base 0.7 m over the zone + offset_m) is let go at rest under it, the vehicle
    hovers 3 s, then flies home climbing to 1.45 m (as the real flights did) and hovers 3 s there.
    Returns the flight (its rows: the truth from the release on) and the rows up to release + 3 s."""
    f = Flight(0.0, drop_zone_ned_m=ZONE_NED_M, drop_bin=drop_bin)
    w = f.w
    zx, zy = ZONE_NED_M
    for i in range(1, 6):
        f.fly([zx * i / 5, zy * i / 5, -RELEASE_ALT_M], 1.0)
    f.fly([zx, zy, -RELEASE_ALT_M], 3.0)
    m, d = w.model, w.data
    qa, va = m.jnt_qposadr[m.joint("bottle_free").id], m.jnt_dofadr[m.joint("bottle_free").id]
    tilt = math.radians(tilt_deg)
    q_tilt = np.array([math.cos(tilt / 2.0), math.sin(tilt / 2.0), 0.0, 0.0])
    d.qpos[qa:qa + 3] = ned_to_enu([zx + offset_m[0], zy + offset_m[1], -0.7])
    d.qpos[qa + 3:qa + 7] = q_frd_ned_to_flu_enu(quat_mul(quat_from_yaw_ned(0.0), q_tilt))
    d.qvel[va:va + 6] = 0.0
    mujoco.mj_forward(m, d)
    f.rows = []
    f.fly([zx, zy, -RELEASE_ALT_M], 3.0)
    settled = list(f.rows)
    for i in range(1, 11):
        k = i / 10
        f.fly([zx * (1 - k), zy * (1 - k), -RELEASE_ALT_M - 0.17 * k], 0.4)
    f.fly([0.0, 0.0, -1.45], 3.0)
    return f, settled


@pytest.mark.parametrize("tilt_deg, offset_m", [(30.0, (0.05, 0.0)), (90.0, (-0.08, 0.08))],
                         ids=["tilted30", "lying"])
def test_a_bottle_dropped_over_the_bin_stays_in_it_and_is_judged_in_the_zone(tilt_deg, offset_m):
    """Dropped 0.7 m into the bin under the hovering vehicle's downwash, the bottle comes to rest
    inside it within 3 s, touching it (the bin counts as the floor: a support), and stays there
    while the vehicle flies home: the judge's dropped_in_zone from the truth rows. (The same
    drops on the bare floor: rolled or slid out by the outwash, 1.3-3.1 m from the zone's centre
    after the return; the inner side is √2 × the radius, so in the bin is in the zone.)"""
    f, settled = drop_flight(tilt_deg, offset_m)
    g = settled[-1]["grasp"]
    print(f"\ndropped at {tilt_deg:.0f} deg: after 3 s at {g['bottle_p']}, after the return at "
          f"{f.rows[-1]['grasp']['bottle_p']}")
    assert g["in_bin"] and g["on_floor"] and g["fingers"] == 0 and not g["held"]
    assert grasp_figures(settled, [], ZONE_NED_M, 0.3)["dropped_in_zone"] is True  # at rest by then
    end = f.rows[-1]["grasp"]
    assert end["in_bin"] and end["on_floor"]
    assert grasp_figures(f.rows, [], ZONE_NED_M, 0.3)["dropped_in_zone"] is True


def test_the_bin_sits_on_the_drop_zone_inside_it():
    w = World({"drop_zone_ned_m": ZONE_NED_M, "drop_zone_radius_m": 0.3}, seed=0)
    m = w.model
    assert w.drop_bin and w.drop_bin_inner_m == pytest.approx(math.sqrt(2.0) * 0.3)
    tray = m.geom("drop_bin_tray").id
    centre = enu_to_ned(m.geom_pos[tray])
    assert centre[:2] == pytest.approx(ZONE_NED_M)
    half = m.geom_size[tray][:2]
    assert math.hypot(*half) == pytest.approx(0.3)  # its corners on the zone's edge
    walls = [m.geom(f"drop_bin_wall_{side}").id for side in "nsew"]
    assert [m.geom_pos[g][2] + m.geom_size[g][2] for g in walls] == pytest.approx([0.12] * 4)  # tops
    assert w.grasp_state()["in_bin"] is False  # the bottle on the cube
    w.close()
    for vehicle in ({}, {"drop_zone_ned_m": ZONE_NED_M, "drop_bin": False}):
        w = World(vehicle, seed=0)
        names = [w.model.geom(i).name for i in range(w.model.ngeom)]
        assert not w.drop_bin and not any(n.startswith("drop_bin") for n in names)
        assert w.grasp_state()["in_bin"] is False
        w.close()


@pytest.mark.parametrize("vehicle, needle", [
    ({"drop_bin": "yes"}, "drop_bin"),
    ({"drop_bin": 1}, "drop_bin"),
    ({"drop_bin_inner_m": -0.2}, "drop_bin_inner_m"),
    ({"drop_bin_inner_m": "wide"}, "drop_bin_inner_m"),
    ({"drop_bin_inner_m": 0.5}, "drop_bin_inner_m"),  # over √2 × 0.3: corners out of the zone
    ({"drop_bin_inner_m": 0.3, "drop_zone_radius_m": 0.2}, "drop_bin_inner_m"),
    ({"drop_bin_wall_m": -0.1}, "drop_bin_wall_m"),
    ({"drop_bin_wall_m": 2.0}, "drop_bin_wall_m"),
])
def test_bad_drop_bin_keys_are_named(vehicle, needle):
    full = {"drop_zone_ned_m": ZONE_NED_M, **vehicle}
    with pytest.raises(WorldError, match=needle):
        World(full, seed=0)
    with pytest.raises(ScenarioError, match=r"vehicle\." + needle):
        parse_scenario({"mission": {"kind": "grasp"}, "vehicle": full}, "g.toml")


def test_a_bin_needs_a_drop_zone():
    with pytest.raises(WorldError, match="'drop_bin'.*drop_zone_ned_m"):
        World({"drop_bin": True}, seed=0)
    with pytest.raises(ScenarioError, match=r"vehicle\.drop_bin"):
        parse_scenario({"mission": {"kind": "hover"}, "vehicle": {"drop_bin": True}}, "h.toml")


# ----------------------------------------------------------------------------------------- judge

def _row(t, held, grip_cmd, fingers=None, bottle_p=(2.0, 0.0, -0.9), axis=(0.0, 0.0, -1.0),
         on_cube=False, on_floor=False, taped=False, approach=(1.0, 0.0, 0.0), grip_axis=(0.0, 0.0, -1.0),
         p=(0.0, 0.0, -1.0), p_vio=None):
    r = {"t": round(t, 3), "wall": 1000.0 + t, "p": list(p), "on_ground": False, "armed": True,
         "crashed": False, "tilt_deg": 1.0,
         "grasp": {"bottle_p": list(bottle_p), "bottle_axis": list(axis), "held": held,
                   "fingers": (3 if held else 0) if fingers is None else fingers, "on_cube": on_cube,
                   "on_floor": on_floor, "taped": taped, "grip_approach": list(approach),
                   "grip_axis": list(grip_axis), "grip_cmd": grip_cmd, "grip_open": grip_cmd}}
    if p_vio is not None:
        r["p_vio_ned"] = list(p_vio)
    return r


def _synthetic(slip_at=None, rest_at=(-0.8, 0.5, -0.03), tilt_deg=30.0):
    """A truth log at 50 Hz: open on the cube until 2 s, closed at 2 s (the gripper 10° off the
    bottle's axis about the approach), lifted (held) from 2.5 s, released at 6 s, at rest at
    rest_at from 7 s to 9 s. slip_at: the fingers lose it from then on (before the release)."""
    rows = []
    tilt = math.radians(tilt_deg)
    axis_on_cube = (0.0, math.sin(tilt), -math.cos(tilt))
    off = math.radians(tilt_deg + 10.0)
    grip_axis = (0.0, math.sin(off), -math.cos(off))
    for k in range(451):
        t = k * 0.02
        kw = {"grip_axis": grip_axis}
        if t < 2.0:
            rows.append(_row(t, False, 1.0, bottle_p=(2.0, 0.0, -0.2), axis=axis_on_cube, on_cube=True, **kw))
        elif t < 2.5:
            rows.append(_row(t, False, 0.0, fingers=3, bottle_p=(2.0, 0.0, -0.2), axis=axis_on_cube,
                             on_cube=True, **kw))
        elif t < 6.0:
            slipped = slip_at is not None and t >= slip_at
            rows.append(_row(t, not slipped, 0.0, fingers=0 if slipped else 3, axis=axis_on_cube, **kw))
        elif t < 7.0:
            rows.append(_row(t, False, 1.0, fingers=0, bottle_p=(-0.8, 0.5, -0.5 + 0.4 * (t - 6.0)), **kw))
        else:
            rows.append(_row(t, False, 1.0, fingers=0, bottle_p=rest_at, on_floor=True, **kw))
    return rows


def test_axis_error_is_pi_periodic_and_about_the_approach():
    x, z = (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)
    a30 = (0.0, math.sin(math.radians(30)), -math.cos(math.radians(30)))
    assert axis_error_deg(a30, x, z) == pytest.approx(30.0, abs=0.01)
    assert axis_error_deg([-v for v in a30], x, z) == pytest.approx(30.0, abs=0.01)  # an axis has no sign
    assert axis_error_deg(a30, x, [-v for v in z]) == pytest.approx(30.0, abs=0.01)
    assert axis_error_deg((0.0, 1.0, 0.0), x, z) == pytest.approx(90.0, abs=0.01)
    # a bottle leaning along the approach is still in the fingers' plane: no wrist error
    lean = (math.sin(math.radians(40)), 0.0, -math.cos(math.radians(40)))
    assert axis_error_deg(lean, x, z) == pytest.approx(0.0, abs=0.01)


def test_the_judge_reads_a_grasp_from_the_truth_log():
    truth = _synthetic()
    # the daemon's close at 2.0 s with its target in PX4's (the VIO's) frame: here the same as the world's
    events = [{"event": "phase", "phase": "takeoff", "_wall": 1000.0 + 0.5},
              {"event": "grasp", "what": "close", "target_ned_m": [2.03, 0.0, -0.24], "_wall": 1000.0 + 2.0},
              {"event": "mission_end", "outcome": "success", "_wall": 1000.0 + 8.5}]
    g = grasp_figures(truth, events, [-0.8, 0.5], 0.3)
    assert g["grasped"] is True
    assert g["theta_err_deg"] == pytest.approx(10.0, abs=0.05)
    assert g["target_abs_err_cm"] == pytest.approx(5.0, abs=0.01)
    assert g["target_pos_err_cm"] is None, "no vehicle position in the event: no relative figure"
    assert g["dropped_in_zone"] is True
    assert g["mission_time_s"] == pytest.approx(8.0, abs=0.03)
    # without the daemon's event the close is the truth's command going closed; no target figure
    g2 = grasp_figures(truth, [], [-0.8, 0.5], 0.3)
    assert g2["theta_err_deg"] == pytest.approx(10.0, abs=0.05) and g2["target_pos_err_cm"] is None


def test_the_target_error_is_relative_to_where_the_vehicle_believes_it_is():
    truth = _synthetic()
    close = {"event": "grasp", "what": "close", "target_ned_m": [2.03, 0.0, -0.24], "_wall": 1000.0 + 2.0}
    # the truth: the vehicle at (0, 0, -1), the bottle's centre at (2, 0, -0.2)
    # PX4's estimate 3 cm north and 4 cm high: the same offset as the target's, so the daemon has
    # the bottle exactly where it is relative to the vehicle; only the absolute figure sees it
    shared = dict(close, vehicle_ned_m=[0.03, 0.0, -1.04])
    g = grasp_figures(truth, [shared], [-0.8, 0.5], 0.3)
    assert g["target_pos_err_cm"] == pytest.approx(0.0, abs=0.01)
    assert g["target_abs_err_cm"] == pytest.approx(5.0, abs=0.01)
    # the vehicle believed right where it is: the whole 5 cm is the localization's
    exact = dict(close, vehicle_ned_m=[0.0, 0.0, -1.0])
    assert grasp_figures(truth, [exact], [-0.8, 0.5], 0.3)["target_pos_err_cm"] == pytest.approx(5.0, abs=0.01)
    # a recheck at the top of the lift is not the close
    recheck = dict(close, what="recheck", target_ned_m=[9.0, 9.0, 9.0], _wall=1000.0 + 4.0)
    g = grasp_figures(truth, [exact, recheck], [-0.8, 0.5], 0.3)
    assert g["target_pos_err_cm"] == pytest.approx(5.0, abs=0.01)


def test_the_judge_does_not_call_a_slip_or_a_miss_a_grasp():
    assert grasp_figures(_synthetic(slip_at=4.0), [], [-0.8, 0.5], 0.3)["grasped"] is False  # slipped out
    never = [dict(r, grasp=dict(r["grasp"], held=False, fingers=0, on_cube=True)) for r in _synthetic()]
    assert grasp_figures(never, [], [-0.8, 0.5], 0.3)["grasped"] is False  # never left the cube
    out = grasp_figures(_synthetic(rest_at=(-0.3, 0.5, -0.03)), [], [-0.8, 0.5], 0.3)
    assert out["grasped"] is True and out["dropped_in_zone"] is False  # 0.5 m from the zone's centre


def _touched_down(rows, fingers: int, dx_m: float = 0.028, t0: float = 3.0, t1: float = 3.2):
    """The rows with the bottle back on the cube's top dx_m from where it stood, t0..t1 s, the
    finger mask ``fingers`` meanwhile (3: both still on it)."""
    out = []
    for r in rows:
        if t0 <= r["t"] < t1:
            g = dict(r["grasp"], held=False, fingers=fingers, on_cube=True, bottle_p=[2.0 + dx_m, 0.0, -0.2])
            r = dict(r, grasp=g)
        out.append(r)
    return out


def test_a_lift_that_drags_the_bottle_in_the_fingers_is_a_grasp():
    # a 50%-CPU-hog flight: held, back on the cube's top 2.8 cm on with both fingers on it, then
    # carried to the bin; the judge called it "not grasped" (a put-down) before it asked the fingers
    dragged = _touched_down(_synthetic(), fingers=3)
    assert grasp_figures(dragged, [], [-0.8, 0.5], 0.3)["grasped"] is True
    # the same contact with the fingers off it is a put-down, whatever happens after
    put_down = _touched_down(_synthetic(), fingers=0)
    assert grasp_figures(put_down, [], [-0.8, 0.5], 0.3)["grasped"] is False


def test_the_target_error_is_taken_in_px4s_frame():
    """The daemon's target is in PX4's local frame (the VIO's: 30° yaw and an offset from the
    world); the judge maps it through the truth log's two views of the vehicle's position."""
    yaw = math.radians(30.0)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s], [s, c]])  # VIO -> world
    org = np.array([2.0, 0.5])

    def to_vio(p):
        xy = rot.T @ (np.asarray(p[:2]) - org)
        return [float(xy[0]), float(xy[1]), p[2]]

    truth = []
    for r in _synthetic():
        p = [0.5 + r["t"] * 0.1, -0.2 * r["t"], -1.0]  # the vehicle moves: the fit needs a spread
        r = dict(r, p=p, p_vio_ned=to_vio(p))
        truth.append(r)
    bottle = truth[100]["grasp"]["bottle_p"]  # at the close (2.0 s)
    target = to_vio([bottle[0] + 0.03, bottle[1] - 0.04, bottle[2]])
    ev = [{"event": "grasp", "what": "close", "target_ned_m": target, "_wall": 1000.0 + 2.0}]
    assert grasp_figures(truth, ev, None)["target_abs_err_cm"] == pytest.approx(5.0, abs=0.05)
    # relative to the vehicle as PX4 has it (here exactly): the same 5 cm, rotated back the same way
    ev[0]["vehicle_ned_m"] = truth[100]["p_vio_ned"]
    assert grasp_figures(truth, ev, None)["target_pos_err_cm"] == pytest.approx(5.0, abs=0.05)


def test_judge_adds_the_grasp_keys_only_for_a_grasp_scenario():
    truth = _synthetic()
    truth[-1] = dict(truth[-1], on_ground=True, armed=False)
    events = [{"event": "mission_end", "outcome": "success", "_wall": 1000.0 + 8.5}]
    grasp = parse_scenario({"mission": {"kind": "grasp"}, "vehicle": {"drop_zone_ned_m": [-0.8, 0.5]}}, "g.toml")
    out = judge(grasp, truth, events, 0, {"realtime_factor": 1.0}, None, None)
    assert out["grasped"] is True and out["dropped_in_zone"] is True
    assert {"outcome", "reason", "phases", "hover_std_cm", "max_tilt_deg", "crashed"} <= set(out)
    assert out["outcome"] == "success", out["reason"]
    hover = parse_scenario({"mission": {"kind": "hover"}}, "h.toml")
    assert "grasped" not in judge(hover, truth, events, 0, {"realtime_factor": 1.0}, None, None)


@pytest.mark.parametrize("vehicle, needle", [
    ({}, "vehicle.drop_zone_ned_m"),
    ({"drop_zone_ned_m": [1.0]}, "vehicle.drop_zone_ned_m"),
    ({"drop_zone_ned_m": [1.0, 0.0], "drop_zone_radius_m": 0}, "vehicle.drop_zone_radius_m"),
    ({"drop_zone_ned_m": [1.0, 0.0], "tape_peel_n": "strong"}, "vehicle.tape_peel_n"),
    ({"drop_zone_ned_m": [1.0, 0.0], "bottle_tilt_deg": 95}, "vehicle.bottle_tilt_deg"),
    ({"drop_zone_ned_m": [1.0, 0.0], "target_pos_m": [1, 2, 3, 4]}, "vehicle.target_pos_m"),
])
def test_bad_grasp_keys_are_named(vehicle, needle):
    with pytest.raises(ScenarioError, match=needle.replace(".", r"\.")):
        parse_scenario({"mission": {"kind": "grasp"}, "vehicle": vehicle}, "g.toml")


# ------------------------------------------------------------------------------------- truth log

GRASP_LOG_KEYS = {"bottle_p", "bottle_axis", "held", "fingers", "on_cube", "on_floor", "taped",
                  "grip_approach", "grip_axis", "grip_cmd", "grip_open", "in_bin"}


def test_both_simulators_log_the_grasp_state(tmp_path):
    """The stand-in's and real PX4's simulators write world.grasp_state() into every truth row
    (Px4Sim's writer is called on a stand-in object: starting it needs a PX4 build)."""
    import io
    import json
    from types import SimpleNamespace

    from aerograsp_sitl.hil_sim import Px4Sim
    from aerograsp_sitl.scenario import default_scenario
    from aerograsp_sitl.sensors import VioStandIn
    from aerograsp_sitl.sim import Sim

    sim = Sim(default_scenario(), ("127.0.0.1", 0), ("127.0.0.1", 9), ("127.0.0.1", 9), camera_port=None,
              truth_log=str(tmp_path / "truth.jsonl"))
    try:
        for _ in range(50):  # settle onto the cube: contacts come from a step
            sim.world.step(np.zeros(6))
        sim._log(0.1, sim.world.truth(), False)
    finally:
        sim.close()
    row = json.loads((tmp_path / "truth.jsonl").read_text().splitlines()[0])
    assert set(row["grasp"]) == GRASP_LOG_KEYS
    assert row["grasp"]["on_cube"] and not row["grasp"]["held"] and row["grasp"]["grip_cmd"] == 1.0

    w = World({"bottle_tilt_deg": 45.0}, seed=0)
    buf = io.StringIO()
    fake = SimpleNamespace(world=w, vio=VioStandIn(seed=0), truth_log=buf, armed=False,
                           motor_cmd=np.zeros(6), arm=None)
    Px4Sim._log(fake, 0.0, w.truth())
    row = json.loads(buf.getvalue())
    assert set(row["grasp"]) == GRASP_LOG_KEYS and row["grasp"]["taped"]
    assert row["grasp"]["bottle_axis"] == pytest.approx([0.0, 0.7071, -0.7071], abs=1e-3)
    w.close()


def test_a_squeeze_that_flickers_between_held_and_the_cube_is_still_a_grasp():
    """The first real-PX4 grasp flight: while the fingers squeezed, the bottle read held, then on
    the cube, then held again for 0.5 s before the lift carried it off. It left its support at the
    last contact; the old judge started at the first `held` and called it put down."""
    truth = _synthetic()
    for r in truth:
        if 2.5 <= r["t"] < 3.0:
            flick = int(r["t"] / 0.06) % 2 == 0
            r["grasp"].update(held=flick, on_cube=not flick, bottle_p=[2.0, 0.0, -0.2])
    assert grasp_figures(truth, [], [-0.8, 0.5], 0.3)["grasped"] is True
    # and a bottle back on the cube after the lift, out of the fingers, is still not a grasp (with
    # both fingers on it, it is a drag: test_a_lift_that_drags_the_bottle_in_the_fingers_is_a_grasp)
    for r in truth:
        if 4.0 <= r["t"] < 4.2:
            r["grasp"].update(held=False, fingers=0, on_cube=True)
    assert grasp_figures(truth, [], [-0.8, 0.5], 0.3)["grasped"] is False


def test_a_grasp_whose_fingers_touch_before_the_command_is_half_closed_is_still_a_grasp():
    # CI, stop 29: the fingers met the 6.5 cm bottle while the closing command was still above
    # half open; the judge took the next row's open-looking command for the release
    truth = []
    for r in _synthetic():
        if 1.94 <= r["t"] < 2.0:
            g = dict(r["grasp"], held=True, fingers=3, on_cube=False, grip_cmd=0.7, grip_open=0.7)
            r = dict(r, grasp=g)
        truth.append(r)
    assert grasp_figures(truth, [], [-0.8, 0.5], 0.3)["grasped"] is True


def _hover_truth(rtf: float, until_s: float = 14.0) -> list[dict]:
    rows = []
    for k in range(int(until_s / 0.02) + 1):
        t = k * 0.02
        up = 2.0 <= t < 12.0
        rows.append({"t": round(t, 3), "wall": 1000.0 + t / rtf, "p": [0.0, 0.0, -1.5 if up else 0.0],
                     "v": [0.0, 0.0, 0.0], "on_ground": not up, "armed": t < 12.5, "crashed": False,
                     "tilt_deg": 0.5})
    return rows


@pytest.mark.parametrize("hover_wall_s, short", [(5.0, False), (3.0, True)])
def test_the_hover_is_timed_on_the_daemons_clock(hover_wall_s, short):
    """At half real time a 5 s hover on the daemon's (wall) clock is 2.5 s simulated: not short."""
    rtf = 0.5
    truth = _hover_truth(rtf)
    hover_at_wall = 1000.0 + 3.0 / rtf
    events = [{"event": "phase", "phase": "takeoff", "_wall": 1000.0 + 2.0 / rtf},
              {"event": "phase", "phase": "hover", "_wall": hover_at_wall},
              {"event": "phase", "phase": "land", "_wall": hover_at_wall + hover_wall_s},
              {"event": "phase", "phase": "landed", "_wall": 1000.0 + 12.2 / rtf},
              {"event": "mission_end", "outcome": "success", "_wall": 1000.0 + 12.3 / rtf}]
    hover = parse_scenario({"mission": {"kind": "hover", "hover_s": 5.0, "takeoff_alt_m": 1.5},
                            "judge": {"min_realtime_factor": 0.4}}, "h.toml")
    out = judge(hover, truth, events, 0, {"realtime_factor": rtf}, None, None)
    assert out["hover_wall_s"] == pytest.approx(hover_wall_s, abs=0.01)
    assert out["hover_s"] == pytest.approx(hover_wall_s * rtf, abs=0.05)
    assert ("hovered" in out["reason"]) is short, out["reason"]


@pytest.mark.parametrize("outcome, ok", [("aborted", True), ("success", False)])
def test_a_stop_request_in_flight_is_judged_by_the_abort_and_the_landing(outcome, ok):
    """SIGTERM mid-hover: the daemon must abort and land; a 'success' then means it ignored it."""
    truth = _hover_truth(1.0)
    events = [{"event": "phase", "phase": "hover", "_wall": 1003.0},
              {"event": "phase", "phase": "land", "_wall": 1008.0},
              {"event": "mission_end", "outcome": outcome, "reason": "x", "_wall": 1012.3}]
    hover = parse_scenario({"mission": {"kind": "hover", "hover_s": 20.0, "takeoff_alt_m": 1.5}}, "h.toml")
    out = judge(hover, truth, events, 1, {"realtime_factor": 1.0}, None, None, termed_at_wall=1008.0)
    assert out["landed_disarmed"] is True and out["mission_end"]["outcome"] == outcome
    assert (out["outcome"] == "success") is ok, out["reason"]
