"""R-anchors: the contract's table (docs/CONTRACTS.md "Detector model"), the training table, k-means.

Anchor k = s*9 + a: size s (w >= h, pixels of the 424x240 image) and angle a*pi/9. The contract puts
the anchor centre of cell (i, j) at ((j+0.5)*424/Fw, (i+0.5)*240/Fh). The network's real receptive
field centre of that cell is (16*j + 15.5, 16*i + 15.5) (SqueezeNet v1.1, pad-0 stem, three stride-2
pools), which drifts up to 8 px from the contract's centre. Training therefore regresses against the
real centres (translation-invariant, so crops work) and export adds a constant to v_x, v_y that
turns those offsets into offsets from the contract's centres; the ONNX file obeys the contract exactly.

The fine level (head "p8", optional): the N_FINE_SIZES smallest sizes x 9 angles once more on the
stride-8 grid of fire7's output, real centres (8*j + 7.5, 8*i + 7.5), contract centres
((j+0.5)*424/Fw8, (i+0.5)*240/Fh8), the same export constant. A 15 px bottle is at most 4 px from a
stride-8 anchor centre instead of 8, which is what decides its best anchor's IoU.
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
FINE_STRIDE = 8
FINE_OFFSET_PX = 7.5
N_FINE_SIZES = 4
MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def _grid(n: int, pools: int) -> int:
    n = (n - 3) // 2 + 1  # conv k3 s2 pad 0
    for _ in range(pools):
        n = -(-(n - 3) // 2) + 1  # ceil pool k3 s2
    return n


def grid_size(h: int, w: int) -> tuple[int, int]:
    """Feature grid of torchvision SqueezeNet v1.1 features (conv k3 s2 pad0, 3 ceil pools k3 s2)."""
    return _grid(h, 3), _grid(w, 3)


def fine_grid_size(h: int, w: int) -> tuple[int, int]:
    """Grid of fire7's output (stride 8), one pool before the last."""
    return _grid(h, 2), _grid(w, 2)


def fine_sizes(sizes_px) -> list:
    """The sizes that also get the stride-8 level: the smallest by area (k-means sorts them so)."""
    return [list(s) for s in sizes_px[:N_FINE_SIZES]]


def levels(sizes_px, hw, fine: bool) -> list[tuple]:
    """(sizes, Fh, Fw, stride, offset_px) of each output for an input of `hw`: the coarse level, then the
    fine one where the head has it (the order of the outputs and of data.Matcher's anchor list)."""
    out = [(sizes_px, *grid_size(*hw), STRIDE, OFFSET_PX)]
    if fine:
        out.append((fine_sizes(sizes_px), *fine_grid_size(*hw), FINE_STRIDE, FINE_OFFSET_PX))
    return out


def anchor_shapes(sizes_px) -> np.ndarray:
    """(len(sizes)*9, 3) array of (w_a, h_a, theta_a) in anchor order k = s*9 + a."""
    out = np.zeros((len(sizes_px) * N_ANGLES, 3))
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


def train_anchors(sizes_px, fh: int, fw: int, stride: int = STRIDE, offset_px: float = OFFSET_PX) -> np.ndarray:
    """(81, Fh, Fw, 5) anchors at the network's receptive-field centres (any crop size)."""
    cx = stride * np.arange(fw) + offset_px
    cy = stride * np.arange(fh) + offset_px
    return _table(anchor_shapes(sizes_px), cx, cy)


def _table(shapes, cx, cy):
    fh, fw = len(cy), len(cx)
    t = np.zeros((len(shapes), fh, fw, 5))
    t[..., 0] = cx[None, None, :]
    t[..., 1] = cy[None, :, None]
    t[..., 2] = shapes[:, 0, None, None]
    t[..., 3] = shapes[:, 1, None, None]
    t[..., 4] = shapes[:, 2, None, None]
    return t


def export_offsets(sizes_px, fh: int, fw: int, stride: int = STRIDE, offset_px: float = OFFSET_PX) -> np.ndarray:
    """(k*6, Fh, Fw) constant added to the raw head output at export (zero except v_x, v_y)."""
    ta = train_anchors(sizes_px, fh, fw, stride, offset_px)
    ca = contract_anchors(sizes_px, fh, fw)
    k = len(ta)
    off = np.zeros((k, 6, fh, fw))
    off[:, 0] = (ta[..., 0] - ca[..., 0]) / ta[..., 2]
    off[:, 1] = (ta[..., 1] - ca[..., 1]) / ta[..., 3]
    return off.reshape(k * 6, fh, fw).astype(np.float32)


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


def anchors_json(sizes_px, fh: int, fw: int, fine: bool = False) -> dict:
    out = {
        "sizes_px": [[float(w), float(h)] for w, h in sizes_px],
        "angles_rad": ANGLES_RAD,
        "input": list(IMAGE_HW),
        "grid": [fh, fw],
        "mean": MEAN,
        "std": STD,
    }
    if fine:
        out["fine"] = {"sizes_px": [[float(w), float(h)] for w, h in fine_sizes(sizes_px)],
                       "grid": list(fine_grid_size(*IMAGE_HW))}
    return out


def load(path) -> dict:
    with open(path) as f:
        return json.load(f)
