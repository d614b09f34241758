"""Independent reference decode + NMS of docs/CONTRACTS.md "Detector model" (numpy + shapely).

Written from the contract by the vision author, separately from both the Rust decoder and the
training author's `training/aerograsp_train/decode.py`; the cross-check compares the Rust
pipeline with each. Same post-processing as the Rust side: top-N by score (ties: lower anchor id
first, id = k*Fh*Fw + i*Fw + j), keep score >= threshold, normalize (w = long side, θ in [0, π)),
greedy NMS (only kept boxes suppress) with the exact polygon IoU (shapely) or the paper's IoU*, then
box voting (each kept box := score-weighted mean of the candidates overlapping it by > nms_iou), then,
where anchors.json has a calibration for the IoU in use (`score_calibration_approx` for IoU* where present, else
`score_calibration`), each kept box's score := sigmoid(bias + weights · features)
of its raw score, its sides and its voters (count and score sum), candidates taken from the block's
`candidate_min_score` and the threshold applied to the new score, best first (ties: lower anchor id).
"""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import Polygon


def safe_exp(x: np.ndarray) -> np.ndarray:
    return np.where(x <= 1.0, np.exp(np.minimum(x, 1.0)), math.e * x)


def corners(b) -> list[tuple[float, float]]:
    cx, cy, w, h, t = b
    c, s = math.cos(t), math.sin(t)
    u, v = (c * w / 2, s * w / 2), (-s * h / 2, c * h / 2)
    return [(cx + sx * u[0] + sy * v[0], cy + sx * u[1] + sy * v[1]) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]


def iou_exact(a, b) -> float:
    if a[2] * a[3] <= 0 or b[2] * b[3] <= 0:
        return 0.0
    pa, pb = Polygon(corners(a)), Polygon(corners(b))
    inter = pa.intersection(pb).area
    union = pa.area + pb.area - inter
    return 0.0 if union <= 0 else inter / union


def iou_approx(a, b) -> float:
    ix = max(0.0, min(a[0] + a[2] / 2, b[0] + b[2] / 2) - max(a[0] - a[2] / 2, b[0] - b[2] / 2))
    iy = max(0.0, min(a[1] + a[3] / 2, b[1] + b[3] / 2) - max(a[1] - a[3] / 2, b[1] - b[3] / 2))
    inter = ix * iy
    union = a[2] * a[3] + b[2] * b[3] - inter
    d = abs(a[4] - b[4]) % math.pi
    d = min(d, math.pi - d)
    return (0.0 if union <= 0 else inter / union) * (1 - d / math.pi)


def normalize(b):
    cx, cy, w, h, t = b
    if h > w:
        w, h, t = h, w, t + math.pi / 2
    t = t % math.pi
    return [cx, cy, w, h, 0.0 if t >= math.pi else t]


def vote(center, pool, nms_iou: float, f):
    """The score-weighted mean box of the (box, score, id) candidates in `pool` overlapping `center`."""
    voters = [(b, s) for b, s, _ in pool if f(center, b) > nms_iou]
    sw = sum(s for _, s in voters)
    if not sw > 0:
        return center
    total = lambda g: sum(s * g(b) for b, s in voters)  # noqa: E731
    mean = lambda g: total(g) / sw  # noqa: E731
    # theta and theta + pi are one box: average the doubled angle as a unit vector
    ss, sc = total(lambda b: math.sin(2 * b[4])), total(lambda b: math.cos(2 * b[4]))
    t = 0.5 * math.atan2(ss, sc) if math.hypot(ss, sc) > 1e-9 * sw else center[4]
    return normalize([mean(lambda b: b[0]), mean(lambda b: b[1]), math.exp(mean(lambda b: math.log(max(b[2], 1e-9)))),
                      math.exp(mean(lambda b: math.log(max(b[3], 1e-9)))), t])


def _level(preds, anchors: dict, spec: dict, first_id: int):
    """(logits, ids, decode(id) -> box) of one level; its ids start at first_id."""
    fh, fw = spec["grid"]
    ih, iw = anchors["input"]
    k_count = len(spec["sizes_px"]) * 9
    p = np.asarray(preds, dtype=np.float64).reshape(k_count, 6, fh * fw)

    def box(aid: int):
        k, cell = divmod(aid - first_id, fh * fw)
        i, j = divmod(cell, fw)
        s, a = divmod(k, 9)
        v = p[k, :, cell]
        wa, ha = spec["sizes_px"][s]
        return [
            (j + 0.5) * iw / fw + v[0] * wa,
            (i + 0.5) * ih / fh + v[1] * ha,
            wa * float(safe_exp(v[2])),
            ha * float(safe_exp(v[3])),
            (anchors["angles_rad"][a] + v[4]) % math.pi,
        ]

    logits = p[:, 5, :].reshape(-1)
    return logits, first_id + np.arange(logits.size), box


def calibrated_score(cal: dict, box, raw: float, voters: int, voter_sum: float) -> float:
    """The contract's score calibration of one kept box (features by name, see docs/CONTRACTS.md)."""
    r = min(max(raw, 1e-7), 1 - 1e-7)
    long_px, short_px = max(max(box[2], box[3]), 0.5), max(min(box[2], box[3]), 0.5)
    value = {"logit": math.log(r) - math.log1p(-r), "log_long_px": math.log(long_px), "log_short_px": math.log(short_px),
             "log_long_px_sq": math.log(long_px) ** 2, "log_voters": math.log(max(voters, 1)),
             "log_voter_score_sum": math.log(max(voter_sum, 1e-7))}
    z = cal["bias"] + sum(w * value[n] for n, w in zip(cal["features"], cal["weights"]))
    return 1 / (1 + math.exp(-z)) if z >= 0 else math.exp(z) / (1 + math.exp(z))


def decode(preds, anchors: dict, threshold=0.5, top_n=64, nms_iou=0.4, iou="exact", voting=True, preds_fine=None):
    """preds (1, 486, Fh, Fw) [+ preds_fine (1, n*54, Fh8, Fw8) where anchors.json has a "fine" level, its
    ids after the coarse ones] -> list of (box [cx, cy, w, h, theta], score, anchor id), best first."""
    if (preds_fine is None) != ("fine" not in anchors):
        raise ValueError("ref_decode: preds_fine must be given exactly when anchors.json has a fine level")
    cal = (anchors.get("score_calibration_approx") if iou == "approx" else None) or anchors.get("score_calibration")
    floor = threshold if cal is None else cal["candidate_min_score"]
    levels = [_level(preds, anchors, anchors, 0)]
    if preds_fine is not None:
        fh, fw = anchors["grid"]
        levels.append(_level(preds_fine, anchors, anchors["fine"], 81 * fh * fw))
    logits = np.concatenate([lv[0] for lv in levels])
    ids = np.concatenate([lv[1] for lv in levels])
    ok = ~np.isnan(logits)
    ids, lg = ids[ok], logits[ok]
    order = np.lexsort((ids, -lg))[:top_n]
    out = []
    for n in order:
        aid, logit = int(ids[n]), float(lg[n])
        score = 1 / (1 + math.exp(-logit))
        if score < floor:
            break
        lv = levels[1] if len(levels) > 1 and aid >= levels[1][1][0] else levels[0]
        out.append((normalize(lv[2](aid)), score, aid))
    f = iou_exact if iou == "exact" else iou_approx
    kept = []
    for cand in out:
        if all(f(k[0], cand[0]) <= nms_iou for k in kept):
            kept.append(cand)
    support = [[(b2, s2) for b2, s2, _ in out if f(b, b2) > nms_iou] for b, _, _ in kept]
    if voting:
        kept = [(vote(b, out, nms_iou, f), s, a) for b, s, a in kept]
    if cal is None:
        return kept
    rescored = [(b, calibrated_score(cal, b, s, len(v), sum(s2 for _, s2 in v)), a) for (b, s, a), v in zip(kept, support)]
    rescored.sort(key=lambda d: (-d[1], d[2]))
    return [d for d in rescored if d[1] >= threshold]


def resize_bilinear(rgb: np.ndarray, dw: int, dh: int) -> np.ndarray:
    """Pixel-centre bilinear (OpenCV INTER_LINEAR, no antialias), as the Rust preprocessing; float64."""
    sh, sw = rgb.shape[:2]

    def coords(n_src, n_dst):
        s = np.maximum((np.arange(n_dst) + 0.5) * (n_src / n_dst) - 0.5, 0.0)
        i0 = np.minimum(np.floor(s).astype(int), n_src - 1)
        i1 = np.minimum(i0 + 1, n_src - 1)
        return i0, i1, s - i0

    x0, x1, wx = coords(sw, dw)
    y0, y1, wy = coords(sh, dh)
    src = rgb.astype(np.float64)
    top = src[y0][:, x0] * (1 - wx)[None, :, None] + src[y0][:, x1] * wx[None, :, None]
    bot = src[y1][:, x0] * (1 - wx)[None, :, None] + src[y1][:, x1] * wx[None, :, None]
    return top * (1 - wy)[:, None, None] + bot * wy[:, None, None]


def preprocess(rgb: np.ndarray, anchors: dict) -> np.ndarray:
    """H×W×3 uint8 RGB -> 1×3×h×w float32, (p/255 − mean)/std, resized to the model input if needed."""
    ih, iw = anchors["input"]
    if rgb.shape[:2] != (ih, iw):
        rgb = resize_bilinear(rgb, iw, ih)
    x = rgb.astype(np.float32) / 255.0
    x = (x - np.asarray(anchors["mean"], np.float32)) / np.asarray(anchors["std"], np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None], dtype=np.float32)
