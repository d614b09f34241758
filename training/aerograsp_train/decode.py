"""Reference decode + NMS of docs/CONTRACTS.md "Detector model", in numpy only.

The Rust cross-check imports this with the test venv (numpy, onnxruntime, shapely; no torch), so
nothing here may import torch. Post-processing (ours; the contract fixes only the decode):
keep the TOP_N highest scores (SqueezeDet's TOP_N_DETECTION = 64), drop scores below `min_score`,
then greedy NMS (a box suppressed by a kept box only) with exact rotated polygon IoU > `nms_iou` (or the
paper's IoU* with iou="approx"), then box voting (`vote_boxes`, as Rust `vision::vote`), then the score
calibration where anchors.json has one for that IoU (calibrate.py, as Rust `vision::calibrate`):
`score_calibration` for the exact IoU, `score_calibration_approx` for IoU* where the file has it (else the
exact one, whose voters were counted with the other IoU).
"""

from __future__ import annotations

import json
import math

import numpy as np

from . import calibrate
from .geometry import IOU, canonical

TOP_N = 64
NMS_IOU = 0.4
MIN_SCORE = 0.3
N_FIELDS = 6


def safe_exp(x):
    """exp(x) for x <= 1, e*x beyond (continuous, SqueezeDet's safe_exp with threshold 1)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 1.0, np.exp(np.minimum(x, 1.0)), math.e * x)


def anchor_table(anchors: dict, level: str | None = None) -> np.ndarray:
    """(k, Fh, Fw, 5) contract anchors from a parsed anchors.json: the coarse level, or with
    level="fine" the optional stride-8 level (its own `sizes_px` and `grid`, the same angles)."""
    spec = anchors if level is None else anchors[level]
    fh, fw = spec["grid"]
    H, W = anchors["input"]
    sizes = spec["sizes_px"]
    angles = anchors["angles_rad"]
    na = len(angles)
    k = len(sizes) * na
    t = np.zeros((k, fh, fw, 5))
    t[..., 0] = ((np.arange(fw) + 0.5) * W / fw)[None, None, :]
    t[..., 1] = ((np.arange(fh) + 0.5) * H / fh)[None, :, None]
    for s, (w, h) in enumerate(sizes):
        for a, th in enumerate(angles):
            t[s * na + a, ..., 2] = w
            t[s * na + a, ..., 3] = h
            t[s * na + a, ..., 4] = th
    return t


def decode_all(preds, anchors: dict):
    """preds (1, 486, Fh, Fw) or (486, Fh, Fw) -> boxes (N, 5), scores (N,), N = 81*Fh*Fw.

    Row order: anchor k, then row i, then column j (index = (k*Fh + i)*Fw + j). A model with the fine
    level gives (preds, preds_fine) and anchors.json a "fine" entry; its rows follow the coarse ones.
    """
    levels = list(preds) if isinstance(preds, (tuple, list)) else [preds]
    names = [None, "fine"][: len(levels)]
    if len(levels) > 2:
        raise ValueError(f"decode: {len(levels)} outputs given, expected preds and at most preds_fine")
    if len(levels) == 2 and "fine" not in anchors:
        raise ValueError("decode: preds_fine given but anchors.json has no \"fine\" level")
    if len(levels) == 1 and "fine" in anchors:
        raise ValueError("decode: anchors.json has a \"fine\" level but preds_fine is missing")
    out = [_decode_level(p, anchors, name) for p, name in zip(levels, names)]
    return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])


def _decode_level(preds, anchors: dict, level):
    p = np.asarray(preds, dtype=np.float64)
    if p.ndim == 4:
        if p.shape[0] != 1:
            raise ValueError(f"decode: batch of {p.shape[0]} given, expected 1")
        p = p[0]
    spec = anchors if level is None else anchors[level]
    fh, fw = spec["grid"]
    k = len(spec["sizes_px"]) * len(anchors["angles_rad"])
    name = "preds" if level is None else "preds_fine"
    if p.shape != (k * N_FIELDS, fh, fw):
        raise ValueError(f"decode: {name} shape {p.shape}, expected {(k * N_FIELDS, fh, fw)}")
    p = p.reshape(k, N_FIELDS, fh, fw)
    a = anchor_table(anchors, level)
    cx = a[..., 0] + p[:, 0] * a[..., 2]
    cy = a[..., 1] + p[:, 1] * a[..., 3]
    w = a[..., 2] * safe_exp(p[:, 2])
    h = a[..., 3] * safe_exp(p[:, 3])
    th = np.mod(a[..., 4] + p[:, 4], math.pi)
    score = 1.0 / (1.0 + np.exp(-p[:, 5]))
    boxes = np.stack([cx, cy, w, h, th], axis=-1).reshape(-1, 5)
    return boxes, score.reshape(-1)


CALIBRATION_KEY = {"exact": "score_calibration", "approx": "score_calibration_approx"}


def nms(boxes, scores, nms_iou: float = NMS_IOU, iou: str = "exact"):
    """Greedy NMS by rotated IoU (`iou`: "exact" or the paper's "approx"); returns kept indices, best first."""
    f = IOU[iou]
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    for i in order:
        if all(f(boxes[i], boxes[j]) <= nms_iou for j in keep):
            keep.append(int(i))
    return np.array(keep, dtype=np.int64)


def vote_and_support(boxes, scores, keep, vote_iou: float, iou: str = "exact"):
    """Box voting and the voters' support in one pass: each kept box -> the score-weighted mean of the
    boxes overlapping it by > vote_iou (itself included), and the count and summed score of those voters
    (the score calibration's evidence, calibrate.py). Centre arithmetic, sides geometric, theta the
    doubled-angle circular mean (1 and 179 deg average to 0, not 90); voters at right angles to each other
    leave the kept box's theta. Returns (voted boxes (M,5), counts (M,), score sums (M,)).
    """
    f = IOU[iou]
    cb = np.stack(canonical(*np.asarray(boxes, dtype=np.float64).T), axis=1)
    out = np.empty((len(keep), 5))
    counts, sums = np.zeros(len(keep), dtype=np.int64), np.zeros(len(keep))
    for n, k in enumerate(keep):
        m = np.array([f(cb[k], c) > vote_iou for c in cb])
        wt = scores[m]
        sw = wt.sum()
        counts[n], sums[n] = int(m.sum()), float(sw)
        if not sw > 0:  # all voters scored 0 (a threshold of 0 on saturated logits): nothing to weigh
            out[n] = cb[k]
            continue
        v = cb[m]
        ssin, scos = np.sum(wt * np.sin(2 * v[:, 4])), np.sum(wt * np.cos(2 * v[:, 4]))
        th = (0.5 * math.atan2(ssin, scos)) % math.pi if math.hypot(ssin, scos) > 1e-9 * sw else cb[k, 4]
        sides = np.exp(np.sum(wt[:, None] * np.log(np.maximum(v[:, 2:4], 1e-9)), axis=0) / sw)
        out[n] = np.stack(canonical(np.sum(wt * v[:, 0]) / sw, np.sum(wt * v[:, 1]) / sw, sides[0], sides[1], th))
    return out, counts, sums


def vote_boxes(boxes, scores, keep, vote_iou: float, iou: str = "exact"):
    """Box voting alone (vote_and_support's boxes)."""
    return vote_and_support(boxes, scores, keep, vote_iou, iou)[0]


def kept_boxes(preds, anchors: dict, floor: float, top_n: int = TOP_N, nms_iou: float = NMS_IOU, vote: bool = True,
               iou: str = "exact"):
    """Decode, top-N, raw-score floor, NMS, then box voting unless vote=False; the raw scores and the voters'
    support come along. Returns (boxes (M,5), raw scores (M,), voter counts (M,), voter score sums (M,))."""
    boxes, scores = decode_all(preds, anchors)
    top = np.argsort(-scores, kind="stable")[:top_n]
    top = top[scores[top] >= floor]
    b, s = boxes[top], scores[top]
    keep = nms(b, s, nms_iou, iou)
    if len(keep) == 0:
        return np.zeros((0, 5)), np.zeros((0,)), np.zeros((0,), dtype=np.int64), np.zeros((0,))
    voted, counts, sums = vote_and_support(b, s, keep, nms_iou, iou)
    return (voted if vote else b[keep]), s[keep], counts, sums


def calibration_key(anchors: dict, iou: str = "exact"):
    """The anchors.json key of the score calibration that post-processing with `iou` uses, or None: the block
    fitted with that IoU's voters, else (IoU* on a file fitted with the exact IoU only) the exact one."""
    return next((k for k in (CALIBRATION_KEY[iou], "score_calibration") if k in anchors), None)


def calibration_for(anchors: dict, iou: str = "exact"):
    """That block itself (calibration_key), or None."""
    key = calibration_key(anchors, iou)
    return None if key is None else anchors[key]


def detect(preds, anchors: dict, min_score: float = MIN_SCORE, top_n: int = TOP_N, nms_iou: float = NMS_IOU,
           vote: bool = True, iou: str = "exact"):
    """Full post-processing: decode, top-N, score threshold, NMS with `iou`, box voting (unless vote=False), and
    the score calibration where anchors.json has one (`calibration_for`; candidates from its
    candidate_min_score, `min_score` then applies to the calibrated score, best first).
    Returns (boxes (M,5), scores (M,))."""
    key = calibration_key(anchors, iou)
    if key is None:
        out, raw, _, _ = kept_boxes(preds, anchors, min_score, top_n, nms_iou, vote, iou)
        return out, raw
    cal = calibrate.check(anchors[key], key)
    out, raw, counts, sums = kept_boxes(preds, anchors, cal["candidate_min_score"], top_n, nms_iou, vote, iou)
    new = np.array([calibrate.calibrated(cal, *row) for row in zip(out, raw, counts, sums)])
    order = np.argsort(-new, kind="stable")
    order = order[new[order] >= min_score]
    return out[order].reshape(-1, 5), new[order]


def without_calibration(anchors: dict) -> dict:
    """The same table with both score calibrations left out: raw network scores (what calibrate.py fits on)."""
    return {k: v for k, v in anchors.items() if k not in CALIBRATION_KEY.values()}


def load_anchors(path) -> dict:
    with open(path) as f:
        return json.load(f)
