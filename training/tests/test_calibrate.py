"""Tests of the score calibration (aerograsp_train/calibrate.py) and its place in the reference decode
(test venv: numpy, shapely; no torch)."""

import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from aerograsp_train import calibrate as C  # noqa: E402
from aerograsp_train import decode as D  # noqa: E402

ANCH = {"sizes_px": [[20 + 10 * s, 8 + 2 * s] for s in range(9)], "angles_rad": [a * math.pi / 9 for a in range(9)],
        "input": [240, 424], "grid": [14, 26], "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225]}


def block(**kw):
    b = dict(candidate_min_score=0.05, features=["log_voters"], weights=[2.0], bias=-1.0)
    b.update(kw)
    return b


def quiet():
    p = np.zeros((486, 14, 26), dtype=np.float32)
    p[5::6] = -10.0
    return p


def test_fit_recovers_the_weights_of_a_logistic_truth():
    rng = np.random.default_rng(3)
    rows = [dict(logit=rng.normal(0, 2), log_voters=math.log(rng.integers(1, 20))) for _ in range(20000)]
    z = np.array([-1.0 + 1.5 * r["logit"] + 0.8 * r["log_voters"] for r in rows])
    y = rng.random(len(rows)) < 1 / (1 + np.exp(-z))
    w, b = C.fit(rows, y, names=["logit", "log_voters"], l2=0.0)
    assert abs(w[0] - 1.5) < 0.1 and abs(w[1] - 0.8) < 0.1 and abs(b + 1.0) < 0.1, (w, b)


def test_fit_refuses_one_class():
    with pytest.raises(ValueError, match="both true and false"):
        C.fit([dict(logit=0.0)] * 3, [True] * 3, names=["logit"])


def test_features_clamp_and_read_the_long_side_first():
    a = C.feature_values([0, 0, 40.0, 10.0, 0], 1.0, 0, 0.0)
    b = C.feature_values([0, 0, 10.0, 40.0, 0], 1.0, 0, 0.0)
    assert a == b and all(math.isfinite(v) for v in a.values())
    assert a["log_voters"] == 0.0 and a["log_long_px"] == pytest.approx(math.log(40))
    assert C.feature_values([0, 0, 0.0, 0.0, 0], 0.5, 1, 0.5)["log_short_px"] == pytest.approx(math.log(0.5))


@pytest.mark.parametrize("bad,field", [
    (dict(features=["area"]), "features[0]"),
    (dict(features=["logit", "logit"], weights=[1.0, 1.0]), "twice"),
    (dict(weights=[1.0, 2.0]), "weights"),
    (dict(bias=float("nan")), "bias"),
    (dict(candidate_min_score=1.0), "candidate_min_score"),
    (dict(extra=1), "unknown field 'extra'"),
])
def test_bad_blocks_name_the_field(bad, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        C.check(block(**bad))


def test_detect_rescores_reorders_and_thresholds_the_calibrated_score():
    p = quiet()
    p[5, 3, 2] = 3.0  # a lone box, raw 0.95: calibrated sigmoid(-1) = 0.27
    for s, logit in [(0, -2.0), (1, -2.1), (2, -2.2)]:  # three raw ~0.11 boxes regressed to one 20x8 box
        k = s * 9
        p[k * 6 + 2, 10, 20] = math.log(20 / (20 + 10 * s))
        p[k * 6 + 3, 10, 20] = math.log(8 / (8 + 2 * s))
        p[k * 6 + 5, 10, 20] = logit
    anchors = dict(ANCH, score_calibration=block())
    boxes, scores = D.detect(p[None], anchors, min_score=0.5)
    assert len(scores) == 1 and scores[0] == pytest.approx(1 / (1 + math.exp(-(2 * math.log(3) - 1))))
    assert boxes[0][0] == pytest.approx((20 + 0.5) * 424 / 26)
    boxes, scores = D.detect(p[None], anchors, min_score=0.0)
    assert list(np.round(scores, 6)) == [round(1 / (1 + math.exp(-(2 * math.log(3) - 1))), 6),
                                         round(1 / (1 + math.exp(1)), 6)]
    # the raw decode sees only the lone box at 0.5
    _, raw = D.detect(p[None], D.without_calibration(anchors), min_score=0.5)
    assert list(np.round(raw, 6)) == [round(1 / (1 + math.exp(-3)), 6)]


def test_detect_refuses_a_bad_block():
    with pytest.raises(ValueError, match="features"):
        D.detect(quiet()[None], dict(ANCH, score_calibration=block(features=[])), min_score=0.5)


def test_each_iou_applies_its_own_block_and_approx_falls_back_to_exact():
    p = quiet()
    p[5, 3, 2] = 3.0  # a lone box, raw 0.95
    exact, approx = block(features=["logit"], weights=[1.0], bias=0.0), block(features=["logit"], weights=[1.0], bias=-1.0)
    both = dict(ANCH, score_calibration=exact, score_calibration_approx=approx)
    _, s_exact = D.detect(p[None], both, min_score=0.0)
    _, s_approx = D.detect(p[None], both, min_score=0.0, iou="approx")
    assert s_exact[0] == pytest.approx(1 / (1 + math.exp(-3)), abs=1e-6)
    assert s_approx[0] == pytest.approx(1 / (1 + math.exp(-2)), abs=1e-6)
    _, s_fallback = D.detect(p[None], dict(ANCH, score_calibration=exact), min_score=0.0, iou="approx")
    assert s_fallback[0] == pytest.approx(s_exact[0])
    assert "score_calibration_approx" not in D.without_calibration(both)


def test_a_bad_approx_block_is_named_by_its_own_key():
    with pytest.raises(ValueError, match="score_calibration_approx.features"):
        D.detect(quiet()[None], dict(ANCH, score_calibration_approx=block(features=[])), min_score=0.5, iou="approx")
