"""evaluate.py's failure breakdown: misses and false positives counted under the right attributes."""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import evaluate as E  # noqa: E402

BOTTLE = {"look": "glass", "shape": {"kind": "wine"}, "tilt_deg": 95.0, "on_cube": True}
CAMERA = {"height_m": 2.2}


def test_attributes_of_a_labelled_bottle():
    a = E.gt_attributes([100.0, 50.0, 30.0, 8.0, 1.0], BOTTLE, CAMERA)
    assert a == {"long_side_px": "0-40", "look": "glass", "kind": "wine", "tilt_deg": "60-120",
                 "on_cube": "true", "cam_height_m": "1.5-3.01"}


def test_box_size_uses_the_long_side_and_buckets_are_half_open():
    assert E.gt_attributes([0, 0, 8.0, 40.0, 0], None, None) == {"long_side_px": "40-80"}
    assert E.gt_attributes([0, 0, 39.99, 8.0, 0], None, None) == {"long_side_px": "0-40"}
    assert E._bucket(180.0, [0, 30, 60, 120, 150, 181]) == "150-181"


def test_recall_and_false_positives_are_counted_per_attribute():
    recs = [({"look": "glass", "long_side_px": "0-40"}, True), ({"look": "glass", "long_side_px": "40-80"}, False),
            ({"look": "clear", "long_side_px": "0-40"}, False)]
    b = E.breakdown(recs, [[0.9, 0.4], [], [0.55, 0.6, 0.2]], threshold=0.5)
    assert b["recall_by"]["look"] == {"clear": [0, 1], "glass": [1, 2]}
    assert b["recall_by"]["long_side_px"] == {"0-40": [1, 2], "40-80": [0, 1]}
    ordered = E.breakdown([({"long_side_px": "160+"}, True), ({"long_side_px": "40-80"}, True)], [], 0.5)
    assert list(ordered["recall_by"]["long_side_px"]) == ["40-80", "160+"]
    assert b["fp_per_image"] == 1.0  # 3 scores >= 0.5 over 3 images
    assert b["images_with_fp"] == 2


def test_no_images_is_not_a_division_by_zero():
    b = E.breakdown([], [], threshold=0.5)
    assert b["fp_per_image"] == 0.0 and b["recall_by"] == {}


def test_theta_error_is_grouped_by_aspect():
    t = E.theta_by_aspect([1.0, 3.0, 20.0], [1.3, 1.4, 5.0])
    assert t == {"1-1.5": {"median": 2.0, "p95": 2.9, "n": 2}, "3+": {"median": 20.0, "p95": 20.0, "n": 1}}


def test_theta_error_is_grouped_by_long_side_in_the_ap_size_ranges():
    t = E.theta_by_size([8.0, 2.0, 4.0, 1.0], [25.0, 39.9, 40.0, 300.0])
    assert list(t) == ["0-40", "40-80", "80+"]
    assert t["0-40"] == {"median": 5.0, "p95": 7.7, "n": 2} and t["40-80"]["n"] == 1 and t["80+"]["median"] == 1.0


def test_theta_error_is_split_at_the_operating_score():
    t = E.theta_by_score([9.0, 1.0, 3.0], [0.2, 0.5, 0.9], 0.5)
    assert t == {"0-0.5": {"median": 9.0, "p95": 9.0, "n": 1}, "0.5+": {"median": 2.0, "p95": 2.9, "n": 2}}


def test_best_f1_threshold_keeps_ties_together():
    # scores 0.9 TP, 0.8 FP, 0.8 TP, 0.3 TP; 4 GTs. At 0.8: 2 TP of 3 kept, recall 0.5 -> F1 0.571;
    # at 0.3: 3 of 4 kept, recall 0.75, precision 0.75 -> F1 0.75 (best); never splits the 0.8 pair.
    b = E.best_f1([0.9, 0.8, 0.8, 0.3], [True, False, True, True], n_gt=4)
    assert b == {"threshold": 0.3, "f1": 0.75, "precision": 0.75, "recall": 0.75}
    assert E.best_f1([0.9], [True], n_gt=0)["threshold"] is None


def test_size_range_ignores_other_sizes_as_coco_does():
    # GT 0 small (30 px), GT 1 large (100 px). Det 0 hits GT 1, det 1 hits GT 0, det 2 is a small FP,
    # det 3 a large FP.
    iou = [[0.0, 0.8], [0.7, 0.0], [0.0, 0.0], [0.0, 0.0]]
    scores = [0.9, 0.8, 0.7, 0.6]
    det_long, gt_long = [100, 30, 25, 120], [30, 100]
    large, n_large = E.match_in_range(iou, scores, det_long, gt_long, 80, 1e9)
    assert (large, n_large) == ([(0.9, True), (0.6, False)], 1)  # the small hit and small FP are dropped
    small, n_small = E.match_in_range(iou, scores, det_long, gt_long, 0, 40)
    assert (small, n_small) == ([(0.8, True), (0.7, False)], 1)


def test_size_range_prefers_a_gt_in_range():
    # one detection overlapping an ignored GT better than a GT in range: it is the in-range GT's TP
    pairs, n = E.match_in_range([[0.9, 0.6]], [0.5], [50], [100, 50], 40, 80)
    assert (pairs, n) == ([(0.5, True)], 1)


def test_plain_matching_takes_the_best_unused_gt_and_the_first_of_ties():
    iou = [[0.6, 0.9], [0.7, 0.95], [0.5, 0.5], [0.55, 0.55]]
    matched, n = E.match_detections(iou, 0.5)
    assert (matched, n) == ([1, 0, -1, -1], 2)
    assert E.match_detections([[0.6, 0.6]], 0.5)[0] == [0]


def test_a_detection_on_a_difficult_gt_is_dropped_and_the_gt_not_counted():
    # GT 1 is mostly hidden: the detection on it is neither TP nor FP, and only GT 0 is to be found
    iou = [[0.0, 0.8], [0.7, 0.0], [0.0, 0.0]]
    matched, n = E.match_detections(iou, 0.5, difficult=[False, True])
    assert (matched, n) == ([None, 0, -1], 1)
    # a visible GT still wins over a difficult one the detection overlaps better
    assert E.match_detections([[0.6, 0.9]], 0.5, difficult=[False, True])[0] == [0]
    # with no detections the GT count still leaves the difficult one out
    assert E.match_detections([], 0.5, difficult=[True, False, False])[1] == 2
    pairs, n_in = E.match_in_range(iou, [0.9, 0.8, 0.7], [100, 100, 100], [100, 100], 80, 1e9, difficult=[False, True])
    assert (pairs, n_in) == ([(0.8, True), (0.7, False)], 1)


def test_false_positives_are_sorted_by_what_they_sit_on():
    # GT 0 found by det 0; det 1 is a second box on GT 0; det 2 touches GT 1 (never found) at IoU 0.3;
    # det 3 overlaps nothing; det 4 is background but below the threshold.
    iou = [[0.9, 0.0], [0.45, 0.0], [0.0, 0.3], [0.05, 0.0], [0.0, 0.0]]
    k = E.fp_kinds(iou, [0, -1, -1, -1, -1], [0.9, 0.8, 0.7, 0.6, 0.2], threshold=0.5)
    assert k == {"background": 1, "duplicate": 1, "off_target": 1}
    assert E.fp_kinds([[], []], [-1, -1], [0.9, 0.9], threshold=0.5) == {"background": 2, "duplicate": 0, "off_target": 0}
