"""Camera ground truth tests: the truth box of the sim's bottle covers the pixels the camera renders
of it, its θ follows the bottle's tilt and the vehicle's roll as the geometry says, "fully visible"
is false when the bottle is out of the frame, cut by the border, behind the camera or hidden by the
arm, and eval_camera_detection.py scores and reports consistently (matching rules without renders;
one end-to-end run against the real detector binary)."""

import json
import math
import subprocess
import sys

import mujoco
import numpy as np
import pytest
from shapely.geometry import MultiPoint

from aerograsp_sitl import camera_truth as ct
from aerograsp_sitl.world import World, q_frd_ned_to_flu_enu, quat_mul

import eval_camera_detection as ev

SUMMARY_KEYS = {"frames", "fully_visible_frames", "detected_in_fully_visible", "detection_rate",
                "theta_matched_frames", "theta_err_median_deg", "theta_err_p95_deg",
                "false_positives", "false_positives_per_frame", "iou_min", "score_threshold"}


def _place(w, yaw_deg=0.0, roll_deg=0.0, height_m=1.0):
    """The vehicle at the origin, height_m up, yawed from north and rolled (FRD), arm as it is."""
    y, r = math.radians(yaw_deg), math.radians(roll_deg)
    q = quat_mul([math.cos(y / 2), 0, 0, math.sin(y / 2)], [math.cos(r / 2), math.sin(r / 2), 0, 0])
    a = w.model.jnt_qposadr[w.model.joint("uam_free").id]
    w.data.qpos[a:a + 3] = [0.0, 0.0, height_m]
    w.data.qpos[a + 3:a + 7] = q_frd_ned_to_flu_enu(q)
    mujoco.mj_forward(w.model, w.data)


def _view(cfg, yaw_deg=0.0, roll_deg=0.0, rgb=False):
    """(truth box, bottle pixel mask, rgb or None) of one frame; the bottle 2 m north, vehicle 1 m up."""
    w = World({"depth_noise": False, **cfg}, seed=0)
    try:
        _place(w, yaw_deg, roll_deg)
        with ct.BottleTruth(w) as truth:
            ids = truth.geom_ids()
            box, mask = truth.box(ids), truth.bottle_mask(ids)
        image = w.render_rgbd()[0] if rgb else None
    finally:
        w.close()
    return box, mask, image


def _pixel_points(mask):
    i, j = np.nonzero(mask)
    return np.stack([j + 0.5, i + 0.5], axis=1)


def _principal_axis_deg(mask):
    p = _pixel_points(mask)
    c = p - p.mean(axis=0)
    _, vecs = np.linalg.eigh(c.T @ c)
    v = vecs[:, -1]
    return math.degrees(math.atan2(v[1], v[0])) % 180.0


def _angle_diff_deg(a, b):
    e = abs(a - b) % 180.0
    return min(e, 180.0 - e)


# (scenario, vehicle roll deg, expected θ deg from the geometry or None when masked)
VIEWS = {
    # upright, seen from the side: the axis is the image vertical
    "upright": ({}, 0.0, 90.0),
    # tilted 60° about the cube's x (north, the view direction): the top leans east = image right,
    # so base -> top points right-up: θ = 180 - (90 - 60) = 150°, and mirrored with the cube yawed
    "tilt60_right": ({"bottle_tilt_deg": 60.0}, 0.0, 150.0),
    "tilt60_left": ({"bottle_tilt_deg": 60.0, "target_yaw_deg": 180.0}, 0.0, 30.0),
    # the vehicle rolled right 15°: the world turns the other way in the image, the top leans left
    "roll15": ({}, 15.0, 75.0),
    # leaning 60° towards the camera: foreshortened to w/h < 1.2, the angle is masked
    "tilt60_towards": ({"bottle_tilt_deg": 60.0, "target_yaw_deg": 90.0}, 0.0, None),
}


@pytest.fixture(scope="module")
def views():
    cache = {}

    def get(name):
        if name not in cache:
            cfg, roll, _ = VIEWS[name]
            cache[name] = _view(cfg, roll_deg=roll, rgb=(name == "tilt60_right"))
        return cache[name]

    return get


@pytest.mark.parametrize("name", ["upright", "tilt60_right", "tilt60_towards"])
def test_truth_box_covers_the_rendered_bottle_and_is_not_much_bigger(views, name):
    box, mask, _ = views(name)
    assert mask.sum() > 80, f"{name}: only {mask.sum()} bottle pixels rendered"
    assert box.fully_visible and box.visible_fraction > 0.95, box
    inside = ct.pixels_inside(box.polygon, mask.shape[1], mask.shape[0])
    covered = (mask & inside).sum() / mask.sum()
    assert covered >= 0.9, f"{name}: {covered:.2f} of the bottle's pixels inside the truth box"
    # the pixels' own tightest oriented rectangle (pixel squares, not centres)
    p = _pixel_points(mask)
    corners = np.concatenate([p + [dx, dy] for dx in (-0.5, 0.5) for dy in (-0.5, 0.5)])
    tight = MultiPoint([tuple(c) for c in corners]).minimum_rotated_rectangle.area
    assert box.w * box.h <= 1.3 * tight, f"{name}: box {box.w * box.h:.0f} px² vs pixels {tight:.0f}"
    assert box.w * box.h >= 0.7 * tight


def test_truth_box_is_where_the_sitl_camera_draws_the_label(views):
    # the RGB frame of World.render_rgbd (what the FrameServer sends): its red label band lies in
    # the box, so the box's pixel convention is the camera frames' own
    box, _, rgb = views("tilt60_right")
    px = rgb.astype(int)
    red = (px[..., 0] > px[..., 1] + 60) & (px[..., 0] > px[..., 2] + 60)
    assert red.sum() > 20
    inside = ct.pixels_inside(box.polygon, rgb.shape[1], rgb.shape[0])
    assert (red & inside).sum() >= 0.95 * red.sum()


@pytest.mark.parametrize("name", ["upright", "tilt60_right", "tilt60_left", "roll15",
                                  "tilt60_towards"])
def test_theta_follows_the_bottle_tilt_and_the_vehicle_roll(views, name):
    box, mask, _ = views(name)
    expected = VIEWS[name][2]
    theta_deg = math.degrees(box.theta_rad)
    assert 0.0 <= theta_deg < 180.0
    if expected is None:
        assert not box.angle_valid and box.w / box.h < ct.ANGLE_MIN_ASPECT, box
        return
    assert box.angle_valid and box.w > box.h
    assert _angle_diff_deg(theta_deg, expected) < 6.0, f"{name}: θ {theta_deg:.1f}°, geometry {expected}°"
    # and the rendered pixels' own long axis agrees
    assert _angle_diff_deg(theta_deg, _principal_axis_deg(mask)) < 4.0


@pytest.fixture(scope="module")
def upright_world():
    w = World({"depth_noise": False}, seed=0)
    truth = ct.BottleTruth(w)
    yield w, truth
    truth.close()
    w.close()


def test_yawing_the_vehicle_moves_the_box_as_the_pinhole_model_says(upright_world):
    w, truth = upright_world
    _place(w, 0.0)
    b0 = truth.box()
    _place(w, 10.0)  # turned right: the bottle moves left by about fx tan(10°)
    b1, mask = truth.box(), truth.bottle_mask()
    shift = b1.cx - b0.cx
    expect = -w.intrinsics()["fx"] * math.tan(math.radians(10.0))
    assert abs(shift - expect) < 0.1 * abs(expect), (shift, expect)
    assert b1.fully_visible
    centroid = _pixel_points(mask).mean(axis=0)
    assert abs(centroid[0] - b1.cx) < 1.5 and abs(centroid[1] - b1.cy) < 3.0


def test_not_fully_visible_out_of_frame_cut_by_the_border_or_behind(upright_world):
    w, truth = upright_world
    _place(w, 90.0)  # the bottle is off to the left
    b, mask = truth.box(), truth.bottle_mask()
    assert not b.in_frame and not b.fully_visible and mask.sum() == 0
    _place(w, 36.0)  # the bottle straddles the left border
    b, mask = truth.box(), truth.bottle_mask()
    assert not b.in_frame and not b.fully_visible
    assert mask.sum() > 50 and mask[:, 0].any(), "the bottle should be cut, not gone"
    assert b.corners[:, 0].min() < 0.0
    _place(w, 30.0)  # a little less: inside again, with the margin
    assert truth.box().fully_visible
    _place(w, 180.0)  # behind the camera
    b = truth.box()
    assert not b.in_front and not b.fully_visible and b.visible_fraction is None


def test_not_fully_visible_when_the_arm_hides_part_of_it(upright_world):
    w, truth = upright_world
    m, d = w.model, w.data
    joints = {n: m.jnt_qposadr[m.joint(n).id] for n in ("shoulder", "elbow")}
    stow = {n: float(d.qpos[a]) for n, a in joints.items()}
    try:
        _place(w, 0.0, height_m=0.45)
        assert truth.box().fully_visible
        d.qpos[joints["shoulder"]] = 0.0  # the arm straight ahead, under the camera's view line
        d.qpos[joints["elbow"]] = 0.0
        mujoco.mj_forward(m, d)
        b = truth.box()
        assert b.in_frame and not b.fully_visible
        assert b.visible_fraction < ct.MIN_VISIBLE_FRACTION
    finally:
        for n, a in joints.items():
            d.qpos[a] = stow[n]
        mujoco.mj_forward(m, d)


def test_oriented_box_follows_the_label_convention():
    # a 40x10 rectangle along 30° (y down): long side w, θ = 30°; the axis given across it flips θ
    # by 90° but keeps w as the long side
    box = ct.box_corners(100.0, 50.0, 40.0, 10.0, math.radians(30.0))
    d = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0))])
    cx, cy, w, h, th, valid = ct.oriented_box(box, np.zeros(2), d)
    assert (cx, cy) == pytest.approx((100.0, 50.0)) and (w, h) == pytest.approx((40.0, 10.0))
    assert math.degrees(th) == pytest.approx(30.0) and valid
    _, _, w, h, th, _ = ct.oriented_box(box, np.zeros(2), np.array([-d[1], d[0]]))
    assert (w, h) == pytest.approx((40.0, 10.0)) and math.degrees(th) == pytest.approx(30.0)
    sq = ct.box_corners(0.0, 0.0, 10.0, 9.0, 0.0)
    assert not ct.oriented_box(sq, np.zeros(2), np.array([1.0, 0.0]))[5]  # 10/9 < 1.2: masked


def _truth(cx=200.0, cy=120.0, w=40.0, h=12.0, theta=math.radians(80.0), visible=True):
    return ct.BottleBox(cx, cy, w, h, theta, True, True, visible, 1.0 if visible else 0.4, 400)


def _det(cx=200.0, cy=120.0, w=40.0, h=12.0, theta=math.radians(80.0)):
    return {"cx": cx, "cy": cy, "w": w, "h": h, "theta_rad": theta, "score": 0.9}


def test_scoring_matches_by_polygon_iou_and_counts_false_positives():
    t = _truth()
    s = ev.score_frame(t, [_det(theta=math.radians(86.0)), _det(cx=50.0)], 424, 240, 0.5)
    assert s["matched"] and s["best_iou"] > 0.5 and s["false_positives"] == 1
    assert s["theta_err_deg"] == pytest.approx(6.0)
    # θ wraps: 179° and 1° are 2° apart
    assert ev.theta_error_deg(math.radians(179.0), math.radians(1.0)) == pytest.approx(2.0)
    # the right place but turned 90°: IoU far below 0.5, so a miss and a false positive
    s = ev.score_frame(t, [_det(theta=math.radians(170.0))], 424, 240, 0.5)
    assert not s["matched"] and s["false_positives"] == 1
    # a bottle cut by the border: a box on its visible part is neither a hit nor a false positive
    cut = _truth(cx=5.0, theta=0.0, visible=False)
    s = ev.score_frame(cut, [_det(cx=10.0, w=20.0, theta=0.0), _det(cx=300.0)], 424, 240, 0.5)
    assert s["false_positives"] == 1


def test_eval_script_reports_a_missing_binary_as_a_setup_error(tmp_path):
    r = subprocess.run([sys.executable, ev.__file__, "--frames", "1", "--bin",
                        str(tmp_path / "no-such-aerograsp"), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no-such-aerograsp" in r.stderr and "not found" in r.stderr


@pytest.mark.e2e
def test_eval_script_end_to_end_with_the_detector(daemon_bin, tmp_path):
    out = tmp_path / "eval"
    r = subprocess.run([sys.executable, ev.__file__, "--frames", "3", "--json", "--out", str(out),
                        "--bin", str(daemon_bin)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert SUMMARY_KEYS <= set(s), SUMMARY_KEYS - set(s)
    assert s["frames"] == 3
    assert 0 <= s["detected_in_fully_visible"] <= s["fully_visible_frames"] <= 3
    # the first three poses (tilts 0/30/60, at 1.8, 1.2 and 2.4 m) show the whole bottle
    assert s["fully_visible_frames"] == 3
    assert s["detection_rate"] == pytest.approx(s["detected_in_fully_visible"] / 3)
    assert s["theta_matched_frames"] <= s["detected_in_fully_visible"]
    assert s["false_positives_per_frame"] == pytest.approx(s["false_positives"] / 3)
    for k in ("theta_err_median_deg", "theta_err_p95_deg"):
        v = s[k]
        assert (v is None) == (s["theta_matched_frames"] == 0) and (v is None or 0 <= v <= 90)
    tilts = s["by_tilt_deg"]
    assert set(tilts) == {"0", "30", "60"}
    assert sum(t["fully_visible_frames"] for t in tilts.values()) == s["fully_visible_frames"]
    assert sum(t["detected"] for t in tilts.values()) == s["detected_in_fully_visible"]
    detail = json.loads((out / "frames.json").read_text())
    assert len(detail["frames"]) == 3
    assert sum(f["matched"] and f["truth"]["fully_visible"] for f in detail["frames"]) == \
        s["detected_in_fully_visible"]
    assert sum(f["false_positives"] for f in detail["frames"]) == s["false_positives"]
    assert sorted(p.name for p in out.glob("frame_*.png")) == \
        ["frame_0000.png", "frame_0001.png", "frame_0002.png"]
