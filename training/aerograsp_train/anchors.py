"""R-anchors: the contract's table (docs/CONTRACTS.md "Detector model"), the training table, k-means.

Anchor k = s*9 + a: size s (w >= h, pixels of the 424x240 image) and angle a*pi/9. The contract puts
the anchor centre of cell (i, j) at ((j+0.5)*424/Fw, (i+0.5)*240/Fh). The network's real receptive
field centre of that cell is (16*j + 15.5, 16*i + 15.5) (SqueezeNet v1.1, pad-0 stem, three stride-2
pools), which drifts up to 8 px from the contract's centre. Training therefore regresses against the
real centres (translation-invariant, so crops work) and export adds a constant to v_x, v_y that
turns those offsets into offsets from the contract's centres; the ONNX file obeys the contract exactly.
"""

from __future__ import annotations

import json
import math

import numpy as np

N_SIZES = 9
N_ANGLES = 9
K = N_SIZES * N_ANGLES
ANGLES_RAD = [a * math.pi / N_ANGLES for a in range(N_ANGLES)]
IMAGE_HW = (240, 424)
STRIDE = 16
OFFSET_PX = 15.5
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def grid_size(h: int, w: int) -> tuple[int, int]:
    """Feature grid of torchvision SqueezeNet v1.1 features (conv k3 s2 pad0, 3 ceil pools k3 s2)."""

    def conv(n):
        return (n - 3) // 2 + 1

    def pool(n):
        return -(-(n - 3) // 2) + 1

    return pool(pool(pool(conv(h)))), pool(pool(pool(conv(w))))


def anchor_shapes(sizes_px) -> np.ndarray:
    """(81, 3) array of (w_a, h_a, theta_a) in anchor order k = s*9 + a."""
    out = np.zeros((K, 3))
    for s, (w, h) in enumerate(sizes_px):
        for a in range(N_ANGLES):
            out[s * N_ANGLES + a] = (w, h, ANGLES_RAD[a])
    return out


def contract_anchors(sizes_px, fh: int, fw: int, image_hw=IMAGE_HW) -> np.ndarray:
    """(81, Fh, Fw, 5) anchors with the contract's centres."""
    H, W = image_hw
    cx = (np.arange(fw) + 0.5) * W / fw
    cy = (np.arange(fh) + 0.5) * H / fh
    return _table(anchor_shapes(sizes_px), cx, cy)


def train_anchors(sizes_px, fh: int, fw: int) -> np.ndarray:
    """(81, Fh, Fw, 5) anchors at the network's receptive-field centres (any crop size)."""
    cx = STRIDE * np.arange(fw) + OFFSET_PX
    cy = STRIDE * np.arange(fh) + OFFSET_PX
    return _table(anchor_shapes(sizes_px), cx, cy)


def _table(shapes, cx, cy):
    fh, fw = len(cy), len(cx)
    t = np.zeros((K, fh, fw, 5))
    t[..., 0] = cx[None, None, :]
    t[..., 1] = cy[None, :, None]
    t[..., 2] = shapes[:, 0, None, None]
    t[..., 3] = shapes[:, 1, None, None]
    t[..., 4] = shapes[:, 2, None, None]
    return t


def export_offsets(sizes_px, fh: int, fw: int) -> np.ndarray:
    """(486, Fh, Fw) constant added to the raw head output at export (zero except v_x, v_y)."""
    ta = train_anchors(sizes_px, fh, fw)
    ca = contract_anchors(sizes_px, fh, fw)
    off = np.zeros((K, 6, fh, fw))
    off[:, 0] = (ta[..., 0] - ca[..., 0]) / ta[..., 2]
    off[:, 1] = (ta[..., 1] - ca[..., 1]) / ta[..., 3]
    return off.reshape(K * 6, fh, fw).astype(np.float32)


def kmeans_sizes(wh: np.ndarray, k: int = N_SIZES, seed: int = 0, iters: int = 100) -> list[list[float]]:
    """YOLOv2 k-means on (w, h) with distance 1 - IoU of centre-aligned boxes; sorted by area."""
    wh = np.asarray(wh, dtype=np.float64)
    rng = np.random.default_rng(seed)
    cent = wh[rng.choice(len(wh), k, replace=False)].copy()
    for _ in range(iters):
        inter = np.minimum(wh[:, None, 0], cent[None, :, 0]) * np.minimum(wh[:, None, 1], cent[None, :, 1])
        iou = inter / (wh[:, 0:1] * wh[:, 1:2] + (cent[:, 0] * cent[:, 1])[None] - inter)
        lab = np.argmax(iou, axis=1)
        new = np.array([np.median(wh[lab == c], axis=0) if np.any(lab == c) else cent[c] for c in range(k)])
        if np.allclose(new, cent):
            break
        cent = new
    cent = cent[np.argsort(cent[:, 0] * cent[:, 1])]
    return [[round(float(max(w, h)), 2), round(float(min(w, h)), 2)] for w, h in cent]  # contract: w >= h


def anchors_json(sizes_px, fh: int, fw: int) -> dict:
    return {
        "sizes_px": [[float(w), float(h)] for w, h in sizes_px],
        "angles_rad": ANGLES_RAD,
        "input": list(IMAGE_HW),
        "grid": [fh, fw],
        "mean": MEAN,
        "std": STD,
    }


def load(path) -> dict:
    with open(path) as f:
        return json.load(f)
