"""Score calibration after NMS (ours): the score of a kept box becomes a logistic model's probability that
it is a true positive at IoU 0.5, from its own confidence, its size and how many candidates back it.

Why: the network's confidence ranks boxes badly across sizes and across images. Its target is the IoU a
positive reaches (SqueezeDet), so a small bottle, whose boxes rarely reach a high IoU, learns to score
like a look-alike stick. A bottle also lights up many neighbouring anchors, and a distractor fewer; NMS
throws that evidence away. On the validation split, the r24 model's kept boxes (500 images, fitted on one
half, scored on the other, both ways): AP@0.5 +0.013 from size alone, +0.030 from the voters alone and
+0.040 from both (training/README.md, "Session 10").

The features, by name (anchors.json `score_calibration.features` lists the ones a model uses, in any
order; Rust `vision::calibrate` knows the same names):
- `logit`: ln(s / (1 - s)) of the kept box's raw score s, s clamped to [1e-7, 1 - 1e-7];
- `log_long_px`, `log_short_px`: ln of the (voted) box's sides, each at least 0.5 px; `log_long_px_sq`
  the first squared;
- `log_voters`: ln of the number of candidates overlapping the kept box by more than the NMS IoU, itself
  included (box voting's voters, whether or not voting is on);
- `log_voter_score_sum`: ln of their summed raw scores.
Calibrated score = sigmoid(bias + sum of weight * feature). Candidates are taken from raw score
`candidate_min_score` up, whatever the final threshold, since the voter counts were fitted that way;
the caller's threshold applies to the calibrated score.

numpy only: the decode imports this in the test venv, which has no torch.
"""

from __future__ import annotations

import math

import numpy as np

FEATURES = ("logit", "log_long_px", "log_short_px", "log_long_px_sq", "log_voters", "log_voter_score_sum")
CANDIDATE_MIN_SCORE = 0.05
SCORE_CLAMP = 1e-7
MIN_SIDE_PX = 0.5
BLOCK_FIELDS = {"candidate_min_score", "features", "weights", "bias", "fitted_on"}


def feature_values(box, score: float, voters: int, voter_score_sum: float) -> dict:
    """Every known feature of one kept box (box = [cx, cy, w, h, theta])."""
    s = min(max(float(score), SCORE_CLAMP), 1.0 - SCORE_CLAMP)
    long_px = max(float(max(box[2], box[3])), MIN_SIDE_PX)
    short_px = max(float(min(box[2], box[3])), MIN_SIDE_PX)
    return {
        "logit": math.log(s / (1.0 - s)),
        "log_long_px": math.log(long_px),
        "log_short_px": math.log(short_px),
        "log_long_px_sq": math.log(long_px) ** 2,
        "log_voters": math.log(max(int(voters), 1)),
        "log_voter_score_sum": math.log(max(float(voter_score_sum), SCORE_CLAMP)),
    }


def check(block, where: str = "score_calibration") -> dict:
    """Validates an anchors.json `score_calibration` block; ValueError naming the field otherwise."""
    if not isinstance(block, dict):
        raise ValueError(f"{where}: want an object")
    extra = sorted(set(block) - BLOCK_FIELDS)
    if extra:
        raise ValueError(f"{where}: unknown field {extra[0]!r}")
    for key in ("candidate_min_score", "features", "weights", "bias"):
        if key not in block:
            raise ValueError(f"{where}: missing field {key!r}")
    floor = block["candidate_min_score"]
    if not (isinstance(floor, (int, float)) and 0.0 <= floor < 1.0):
        raise ValueError(f"{where}.candidate_min_score: want a number in [0, 1), got {floor!r}")
    names, weights = block["features"], block["weights"]
    if not isinstance(names, list) or not names:
        raise ValueError(f"{where}.features: want a non-empty list of names")
    for n, name in enumerate(names):
        if name not in FEATURES:
            raise ValueError(f"{where}.features[{n}] = {name!r}: not one of {', '.join(FEATURES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{where}.features: a name is listed twice")
    if not isinstance(weights, list) or len(weights) != len(names):
        raise ValueError(f"{where}.weights: want {len(names)} numbers, one per feature")
    for n, w in enumerate(weights + [block["bias"]]):
        if not (isinstance(w, (int, float)) and math.isfinite(w)):
            field = f"weights[{n}]" if n < len(weights) else "bias"
            raise ValueError(f"{where}.{field}: want a finite number, got {w!r}")
    return block


def calibrated(block: dict, box, score: float, voters: int, voter_score_sum: float) -> float:
    f = feature_values(box, score, voters, voter_score_sum)
    z = block["bias"] + sum(w * f[name] for name, w in zip(block["features"], block["weights"]))
    return 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))


def fit(rows: list[dict], is_tp, names=FEATURES, l2: float = 1e-3, iterations: int = 50) -> tuple[list, float]:
    """Logistic regression of is_tp on the named features (Newton's method on standardized features,
    L2 `l2` on the standardized weights, not the bias); returns (weights, bias) for the raw features."""
    X = np.array([[r[n] for n in names] for r in rows], dtype=np.float64)
    y = np.asarray(is_tp, dtype=np.float64)
    if len(X) == 0 or y.min() == y.max():
        raise ValueError(f"calibration fit: need both true and false positives, got {int(y.sum())} of {len(y)}")
    mu, sd = X.mean(0), X.std(0)
    sd[sd < 1e-12] = 1.0
    Z = np.hstack([(X - mu) / sd, np.ones((len(X), 1))])
    w = np.zeros(Z.shape[1])
    reg = np.full(Z.shape[1], l2 * len(X))
    reg[-1] = 0.0
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-(Z @ w)))
        grad = Z.T @ (p - y) + reg * w
        hess = (Z * (p * (1 - p))[:, None]).T @ Z + np.diag(reg) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-10:
            break
    weights = w[:-1] / sd
    bias = float(w[-1] - np.sum(weights * mu))
    return [float(v) for v in weights], bias
