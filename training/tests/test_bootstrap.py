"""evaluate.py's bootstrap over images: the weighted AP equals the AP of repeated images, and the intervals
narrow as the split grows."""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import evaluate as E  # noqa: E402


def test_weighted_ap_equals_the_ap_of_the_repeated_detections():
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(1, 40))
        scores = np.round(rng.random(n), 1)  # one decimal: ties between different detections too
        tps = rng.random(n) < 0.6
        w = rng.integers(0, 4, n)
        n_gt = int(tps.sum() + rng.integers(0, 5)) or 1
        rep_s, rep_t = np.repeat(scores, w), np.repeat(tps, w)
        order = np.argsort(-scores, kind="stable")
        got = E.weighted_voc_ap(tps[order], w[order], n_gt * 2)
        want = E.voc_ap(rep_s, rep_t, n_gt * 2)
        assert abs(got - want) < 1e-12, (scores, tps, w, n_gt)


def _split(n_img, rng, p_find=0.7):
    """A made-up evaluation: one GT per image, found with probability p_find (TP scores higher than FPs),
    a false positive in every third image, and a theta error per TP."""
    det_image, scores, tps, theta_image, theta = [], [], [], [], []
    for i in range(n_img):
        if rng.random() < p_find:
            det_image.append(i); scores.append(0.5 + 0.5 * rng.random()); tps.append(True)
            theta_image.append(i); theta.append(abs(rng.normal(0, 5)))
        if i % 3 == 0:
            det_image.append(i); scores.append(0.8 * rng.random()); tps.append(False)
    return det_image, scores, tps, [1] * n_img, theta_image, theta


def test_intervals_hold_the_estimate_and_narrow_with_more_images():
    rng = np.random.default_rng(0)
    small = _split(200, rng)
    b = E.bootstrap(*small, resamples=400, seed=1)
    ap = E.voc_ap(small[1], small[2], 200)
    assert b["ap50_all_point"]["lo"] < ap < b["ap50_all_point"]["hi"]
    p95 = float(np.percentile(small[5], 95))
    assert b["theta_err_deg_p95"]["lo"] < p95 < b["theta_err_deg_p95"]["hi"]
    # the same images four times over: the standard error of a mean-like figure halves
    det_image, scores, tps, gts, theta_image, theta = small
    big = ([d + k * 200 for k in range(4) for d in det_image], scores * 4, tps * 4, gts * 4,
           [t + k * 200 for k in range(4) for t in theta_image], theta * 4)
    bb = E.bootstrap(*big, resamples=400, seed=1)
    ratio = bb["ap50_all_point"]["se"] / b["ap50_all_point"]["se"]
    assert 0.35 < ratio < 0.65, ratio
    assert E.bootstrap(*small, resamples=400, seed=1) == b  # seeded: the card's figures are reproducible


def test_nothing_to_resample_gives_no_intervals():
    assert E.bootstrap([], [], [], [], [], [], resamples=100) == {}
    assert E.bootstrap([0], [0.9], [True], [1], [], [], resamples=0) == {}
    b = E.bootstrap([0], [0.9], [False], [1], [], [], resamples=20)
    assert b["ap50_all_point"]["hi"] == 0.0 and b["theta_err_deg_p95"] is None
