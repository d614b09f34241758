"""Tests of the numpy reference decode, geometry and AP code (test venv: numpy, shapely; no torch)."""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from aerograsp_train import decode as D  # noqa: E402
from aerograsp_train.geometry import corners, rotated_iou, wrap_residual  # noqa: E402

ANCH = {"sizes_px": [[10 + 10 * s, 5 + 3 * s] for s in range(9)], "angles_rad": [a * math.pi / 9 for a in range(9)],
        "input": [240, 424], "grid": [14, 26], "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}


def test_decode_module_does_not_import_torch():
    # in a fresh interpreter: with torch installed, another test module of the same run may import it
    import subprocess

    code = ("import sys; sys.path.insert(0, sys.argv[1]); from aerograsp_train import decode, geometry; "
            "sys.exit('torch' in sys.modules)")
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    assert subprocess.run([sys.executable, "-c", code, here]).returncode == 0


def test_rotated_iou_matches_shapely_on_random_boxes():
    shapely = pytest.importorskip("shapely")
    from shapely.geometry import Polygon

    rng = np.random.default_rng(1)
    for _ in range(300):
        b1 = np.r_[rng.uniform(0, 400, 2), rng.uniform(1, 80, 2), rng.uniform(0, math.pi)]
        b2 = b1 + np.r_[rng.normal(0, 15, 2), rng.normal(0, 10, 2), rng.normal(0, 0.6)]
        b2[2:4] = np.abs(b2[2:4]) + 0.5
        p1, p2 = Polygon(corners(b1)[0]), Polygon(corners(b2)[0])
        ref = p1.intersection(p2).area / p1.union(p2).area
        assert abs(rotated_iou(b1, b2) - ref) < 1e-9
    assert shapely is not None


def test_rotated_iou_identical_swapped_and_periodic_boxes():
    b = [200.0, 100.0, 40.0, 10.0, 0.3]
    assert rotated_iou(b, b) == pytest.approx(1.0)
    assert rotated_iou(b, [200, 100, 10, 40, 0.3 + math.pi / 2]) == pytest.approx(1.0)
    assert rotated_iou(b, [200, 100, 40, 10, 0.3 + math.pi]) == pytest.approx(1.0)
    assert rotated_iou(b, [300, 100, 40, 10, 0.3]) == 0.0


def test_wrap_residual_is_periodic_in_pi():
    assert wrap_residual(math.radians(179) - math.radians(1)) == pytest.approx(math.radians(-2))
    assert -math.pi / 2 < wrap_residual(-math.pi / 2) <= math.pi / 2


def test_decode_puts_an_encoded_box_back_at_the_contract_anchor():
    fh, fw = ANCH["grid"]
    preds = np.zeros((1, 486, fh, fw), dtype=np.float32)
    preds[0, 5::6] = -10.0  # every anchor unconfident
    k, i, j = 4 * 9 + 8, 3, 20  # size 4, angle 8*pi/9
    wa, ha = ANCH["sizes_px"][4]
    cxa, cya = (j + 0.5) * 424 / fw, (i + 0.5) * 240 / fh
    gt = [cxa + 3.0, cya - 2.0, wa * 1.2, ha * 0.9, (8 * math.pi / 9 + 0.2) % math.pi]
    preds[0, k * 6:(k + 1) * 6, i, j] = [3.0 / wa, -2.0 / ha, math.log(1.2), math.log(0.9), 0.2, 5.0]
    boxes, scores = D.detect(preds, ANCH)
    assert len(boxes) == 1
    np.testing.assert_allclose(boxes[0], gt, atol=1e-4)
    assert scores[0] == pytest.approx(1 / (1 + math.exp(-5)), rel=1e-6)


def test_safe_exp_is_linear_above_one():
    assert D.safe_exp(2.0) == pytest.approx(2 * math.e)
    assert D.safe_exp(0.5) == pytest.approx(math.exp(0.5))


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[100, 100, 40, 10, 0.1], [101, 100, 40, 10, 0.12], [300, 50, 40, 10, 1.0]])
    keep = D.nms(boxes, np.array([0.6, 0.9, 0.5]))
    assert list(keep) == [1, 2]


def test_decode_rejects_a_wrong_shape_with_a_clear_error():
    with pytest.raises(ValueError, match="preds shape"):
        D.decode_all(np.zeros((1, 480, 14, 26)), ANCH)


def test_voc_ap_all_point():
    import evaluate

    assert evaluate.voc_ap([0.9, 0.8], [True, True], 2) == pytest.approx(1.0)
    assert evaluate.voc_ap([0.9, 0.8], [False, True], 2) == pytest.approx(0.25)
    assert evaluate.voc_ap([], [], 3) == 0.0


def test_vote_averages_overlapping_boxes_by_score_and_across_the_theta_seam():
    # 178 and 4 deg, weights 3:1, 4 px apart: one direction near 179.5 deg (not ~135), centre 1 px over.
    boxes = np.array([[100.0, 50.0, 40.0, 10.0, math.radians(178)], [104.0, 50.0, 10.0, 40.0, math.radians(94)]])
    scores = np.array([0.75, 0.25])
    v = D.vote_boxes(boxes, scores, [0], 0.4)[0]
    assert abs(v[0] - 101.0) < 1e-9 and abs(v[2] - 40.0) < 1e-9 and abs(v[3] - 10.0) < 1e-9
    t = 0.5 * math.degrees(math.atan2(0.75 * math.sin(math.radians(356)) + 0.25 * math.sin(math.radians(8)),
                                      0.75 * math.cos(math.radians(356)) + 0.25 * math.cos(math.radians(8)))) % 180
    assert abs(math.degrees(v[4]) - t) < 1e-9 and 178 < t < 180


def test_vote_leaves_boxes_without_overlapping_voters_alone():
    boxes = np.array([[100.0, 50.0, 40.0, 10.0, 0.3], [300.0, 50.0, 40.0, 10.0, 1.0]])
    v = D.vote_boxes(boxes, np.array([0.9, 0.8]), [0, 1], 0.4)
    np.testing.assert_allclose(v, boxes, atol=1e-12)


def test_approx_iou_folds_the_angle_like_the_rust_iou_star():
    from aerograsp_train.geometry import approx_iou

    a = [100.0, 50.0, 40.0, 10.0, math.radians(1)]
    assert approx_iou(a, a) == pytest.approx(1.0)
    # 1 deg vs 179 deg: 2 deg apart, not 178
    assert approx_iou(a, [100.0, 50.0, 40.0, 10.0, math.radians(179)]) == pytest.approx(1 - 2 / 180)
    # at right angles the factor is 1/2; w/h given swapped is the same box
    assert approx_iou(a, [100.0, 50.0, 10.0, 40.0, math.radians(91)]) == pytest.approx(1.0)
    assert approx_iou(a, [100.0, 50.0, 40.0, 10.0, math.radians(91)]) == pytest.approx(0.5)
    assert approx_iou(a, [200.0, 50.0, 40.0, 10.0, 0.0]) == 0.0
    assert approx_iou(a, [100.0, 50.0, 0.0, 10.0, 0.0]) == 0.0
    assert approx_iou(a, [float("nan"), 50.0, 40.0, 10.0, 0.0]) == 0.0
