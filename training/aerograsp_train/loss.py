"""SqueezeDet loss with a periodic angle term (nn_skeleton._add_loss_graph, KITTI coefficients).

- bbox: 5 * sum over positives of (dv_x^2 + dv_y^2 + dv_w^2 + dv_h^2 + m_theta * wrap(dv_theta)^2) / N_obj,
  with wrap into [-pi/2, pi/2) so 179 deg vs 1 deg costs 2 deg, and m_theta = 0 for angle-free
  (near-round) boxes.
- confidence: 75 * sum_pos (sigmoid - IoU(decoded prediction, its GT))^2 / N_obj
  + 100 * sum_neg sigmoid^2 / (N_anchors - N_obj); the IoU target is exact (polygon) and carries no
  gradient, as in SqueezeDet where it is assigned to a variable. conf_target="one" (ours, an option)
  trains positives toward 1 instead: with the IoU target a small bottle, whose boxes rarely reach a
  high IoU, learns to score ~0.6 and ranks below look-alike distractors.
- theta_weight (ours, an option, default 1 = SqueezeDet's) multiplies the angle term inside bbox: at 1 a
  20 deg error on a stubby 12 px bottle costs what a 4 px shift does, and the tail of the angle errors
  is such bottles.
- no class term (one class).
- optional (ours), hard negatives: hard_neg * sum over the 3*n_pos(i) (at least 8) highest-scoring
  background anchors of each image i of sigmoid^2 / sum_i of that count. Background: neither positive
  nor "near" (IoU >= 0.3 with a GT; those sit beside the positives, look the same, and NMS removes them;
  a first try that mined them too kept the term at ~3.5 while pulling the positives' scores down). SqueezeDet's negative term spreads 100
  over ~29k anchors an image, so a background anchor scoring 0.8 costs almost nothing; at step 9174
  3.7 such background boxes an image scored >= 0.5 and they, not misses, kept AP@0.5 at 0.32.
  This is SSD's 3:1 hard-negative mining applied to SqueezeDet's squared confidence loss.
- anchors around a mostly hidden ("difficult") bottle, the batch's `ignore`, are in no confidence term.
N_obj counts the positives of the whole batch.

Layout: the head's outputs (one (B, k*6, Fh, Fw) tensor, or a tuple of them for a fine-level head) are
flattened to (B, N, 6) in anchor order (level, k, i, j), the order of data.Matcher's anchor list; the
batch's arrays may come as grids or flat, their flat order is the same.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
import torch

from .geometry import corners

K = 81


def decode_train(delta: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """(N,5) raw deltas at (N,5) training anchors -> boxes (safe_exp as the contract)."""
    e = lambda x: np.where(x <= 1, np.exp(np.minimum(x, 1)), math.e * x)  # noqa: E731
    return np.stack([anchors[:, 0] + delta[:, 0] * anchors[:, 2], anchors[:, 1] + delta[:, 1] * anchors[:, 3],
                     anchors[:, 2] * e(delta[:, 2]), anchors[:, 3] * e(delta[:, 3]),
                     np.mod(anchors[:, 4] + delta[:, 4], math.pi)], axis=1)


def pair_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact IoU of box a[i] with b[i]."""
    if len(a) == 0:
        return np.zeros(0)
    a = a.copy()
    b = b.copy()
    a[:, 2:4] = np.maximum(a[:, 2:4], 1e-3)
    mid = (a[:, :2] + b[:, :2]) / 2
    a[:, :2] -= mid
    b[:, :2] -= mid
    pa, pb = shapely.polygons(corners(a)), shapely.polygons(corners(b))
    inter = shapely.area(shapely.intersection(pa, pb))
    return inter / np.maximum(a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter, 1e-9)


def hard_negative_term(conf: torch.Tensor, pos: torch.Tensor, near: torch.Tensor | None = None, ratio: int = 3,
                       min_per_image: int = 8) -> torch.Tensor:
    """Mean sigmoid^2 over each image's ratio*n_pos (>= min_per_image) highest-scoring background anchors."""
    B = conf.shape[0]
    c = conf.reshape(B, -1)
    excluded = pos.reshape(B, -1) > 0
    if near is not None:
        excluded = excluded | (near.reshape(B, -1) > 0)
    neg = c.masked_fill(excluded, -1.0)  # excluded anchors sort last
    n_pos = pos.reshape(B, -1).sum(1)
    n_free = (~excluded).sum(1)
    total, count = conf.new_zeros(()), 0
    for i in range(B):
        k = int(min(max(ratio * int(n_pos[i]), min_per_image), int(n_free[i])))
        if k <= 0:
            continue
        top = torch.topk(neg[i], k).values
        total = total + (top.clamp(min=0) ** 2).sum()
        count += k
    return total / max(count, 1)


CONF_TARGETS = ("iou", "one")


def flatten_preds(preds) -> torch.Tensor:
    """One (B, k*6, Fh, Fw) tensor or a tuple of them -> (B, N, 6), anchors in (level, k, i, j) order."""
    outs = []
    for p in preds if isinstance(preds, (tuple, list)) else (preds,):
        B, C, fh, fw = p.shape
        outs.append(p.reshape(B, C // 6, 6, fh * fw).permute(0, 1, 3, 2).reshape(B, -1, 6))
    return torch.cat(outs, 1) if len(outs) > 1 else outs[0]


def squeezedet_loss(preds, batch: dict, hard_neg: float = 0.0, conf_target: str = "iou", theta_weight: float = 1.0):
    if conf_target not in CONF_TARGETS:
        raise ValueError(f"conf_target must be one of {CONF_TARGETS}, not {conf_target!r}")
    if not (math.isfinite(theta_weight) and theta_weight >= 0):
        raise ValueError(f"theta_weight must be finite and >= 0, not {theta_weight!r}")
    p = flatten_preds(preds)
    B, N = p.shape[:2]
    delta = p[..., :5]
    conf = torch.sigmoid(p[..., 5])
    pos_np = batch["pos"].reshape(B, -1)
    if pos_np.shape[1] != N:
        raise ValueError(f"loss: the batch has {pos_np.shape[1]} anchors an image, the head {N}")
    # the batch is numpy (data.BatchMaker); its tensors go where the predictions are (train.py --device)
    def on_device(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a).to(p.device)

    pos = on_device(pos_np.astype(np.float32))
    n_obj = float(max(pos_np.sum(), 1))
    tgt = on_device(batch["target"].reshape(B, N, 5))
    tmask = on_device(batch["theta_mask"].reshape(B, N))
    d = delta - tgt
    dth = d[..., 4] - math.pi * torch.floor(d[..., 4] / math.pi + 0.5)
    bbox = 5.0 * (pos * ((d[..., :4] ** 2).sum(-1) + theta_weight * tmask * dth ** 2)).sum() / n_obj

    # IoU targets for the positives, from the current predictions (no gradient)
    iou_t = np.zeros(pos_np.shape, dtype=np.float32)
    idx = np.nonzero(pos_np)
    if len(idx[0]):
        dl = delta.detach().cpu().numpy()[idx].astype(np.float64)
        an = batch["anchors"].reshape(N, 5)[idx[1]]
        pred = decode_train(dl, an)
        gt = np.stack([batch["gt"][bi][1][batch["gt"][bi][0].reshape(-1)[n]] for bi, n in zip(*idx)])
        iou_t[idx] = pair_iou(pred, gt)
    iou_t = on_device(iou_t)
    conf_t = iou_t if conf_target == "iou" else torch.ones_like(iou_t)
    conf_pos = 75.0 * (pos * (conf - conf_t) ** 2).sum() / n_obj
    # anchors on a mostly hidden bottle (data.Matcher's `ignore`) are no one's negatives
    ignore = on_device(batch["ignore"].reshape(B, N).astype(np.float32)) if "ignore" in batch else torch.zeros_like(pos)
    conf_neg = 100.0 * ((1 - pos) * (1 - ignore) * conf ** 2).sum() / (pos.numel() - n_obj)
    total = bbox + conf_pos + conf_neg
    parts = {}
    if hard_neg > 0:
        excluded = [batch[k].reshape(B, N) for k in ("near", "ignore") if k in batch]
        hard = hard_neg * hard_negative_term(conf, pos, on_device(np.logical_or.reduce(excluded)) if excluded else None)
        total = total + hard
        parts["conf_hard"] = hard.item()
    return total, dict(bbox=bbox.item(), conf_pos=conf_pos.item(), conf_neg=conf_neg.item(), **parts,
                       mean_iou=float(iou_t[pos > 0].mean()) if len(idx[0]) else 0.0, n_obj=n_obj)
