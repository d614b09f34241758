"""Edits of one RGB-D camera frame that make the daemon's detector see what is not there: a ghost
(the scene's near objects a second time, beside themselves) and a roll (the whole frame turned
about its principal point). The FrameRelay (faults.py) applies them to frames on their way to the
daemon; both are pure functions of the frame, so they are tested without sockets.

Why these two, and not a pasted sprite: neither needs to know where the bottle is, and what they
make is consistent in colour *and* depth, so the daemon's localization places what it detects as
firmly as the real bottle. A ghost gives a second bottle with the real one's look, size and depth,
``shift_px`` to the side (at 1 m and the D435's ~300 px focal length, 100 px is ~0.33 m): a phantom
that best-score selection takes as often as the real one. A roll turns every box's angle by
``roll_deg`` (a camera slipping in its mount) and moves every box that is not at the principal
point around it.
"""

from __future__ import annotations

import math

import numpy as np

# A shifted pixel replaces the frame's own only where it is this much nearer (mm): the floor, seen
# shifted along an image row, is at about the depth it replaces, and would otherwise show as a
# per-pixel mix of two floor textures; what stands on the floor (the cube, the bottle) is nearer.
GHOST_MIN_GAP_MM = 50


def ghost(rgb: np.ndarray, depth_mm: np.ndarray, shift_px: int,
          min_gap_mm: int = GHOST_MIN_GAP_MM) -> tuple[np.ndarray, np.ndarray]:
    """The frame z-merged with itself moved ``shift_px`` to the right (negative: left): a shifted
    pixel wins where it has depth and is ``min_gap_mm`` nearer than the frame's own pixel (or the
    frame's own has none)."""
    w = depth_mm.shape[1]
    _check(rgb, depth_mm)
    s = int(shift_px)
    if s == 0 or abs(s) >= w:
        return rgb.copy(), depth_mm.copy()
    sh_rgb = np.zeros_like(rgb)
    sh_d = np.zeros_like(depth_mm)
    if s > 0:
        sh_rgb[:, s:], sh_d[:, s:] = rgb[:, :w - s], depth_mm[:, :w - s]
    else:
        sh_rgb[:, :w + s], sh_d[:, :w + s] = rgb[:, -s:], depth_mm[:, -s:]
    own = depth_mm.astype(np.int32)
    shifted = sh_d.astype(np.int32)
    take = (shifted > 0) & ((own == 0) | (shifted + int(min_gap_mm) < own))
    out_rgb = np.where(take[..., None], sh_rgb, rgb)
    out_d = np.where(take, sh_d, depth_mm)
    return out_rgb.astype(np.uint8), out_d.astype(np.uint16)


def roll(rgb: np.ndarray, depth_mm: np.ndarray, roll_deg: float, cx: float,
         cy: float) -> tuple[np.ndarray, np.ndarray]:
    """The frame turned ``roll_deg`` about (cx, cy) (positive: clockwise on the screen, as image
    y points down, so a box's angle measured from +x towards +y grows by roll_deg), nearest
    neighbour; what comes from outside the frame is black without depth."""
    h, w = depth_mm.shape
    _check(rgb, depth_mm)
    a = math.radians(float(roll_deg))
    c, s = math.cos(a), math.sin(a)
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    du, dv = uu - cx, vv - cy
    # each output pixel reads the source pixel that the rotation carries onto it (the inverse map)
    su = np.rint(c * du + s * dv + cx).astype(np.int64)
    sv = np.rint(-s * du + c * dv + cy).astype(np.int64)
    inside = (su >= 0) & (su < w) & (sv >= 0) & (sv < h)
    su, sv = np.clip(su, 0, w - 1), np.clip(sv, 0, h - 1)
    out_rgb = np.where(inside[..., None], rgb[sv, su], 0).astype(np.uint8)
    out_d = np.where(inside, depth_mm[sv, su], 0).astype(np.uint16)
    return out_rgb, out_d


def _check(rgb: np.ndarray, depth_mm: np.ndarray) -> None:
    h, w = depth_mm.shape
    if rgb.shape != (h, w, 3):
        raise ValueError(f"frame edit: rgb is {rgb.shape}, depth {depth_mm.shape}")
