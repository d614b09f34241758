"""Oriented-box geometry in numpy: corners, angle wrapping, exact polygon IoU and the paper's IoU*.

Boxes are (cx, cy, w, h, theta) in pixels of the 424x240 image, long side `w`, theta the angle of
the long side from image +x towards +y (y down), in [0, pi). Kept free of torch so the reference
decode (and the Rust cross-check's Python side) can use it with only numpy installed.
"""

from __future__ import annotations

import math

import numpy as np

PI = math.pi


def wrap_angle_pi(theta):
    """Wrap angles into [0, pi) (a box is symmetric under theta + pi)."""
    return np.mod(theta, PI)


def wrap_residual(d):
    """Wrap an angle difference into (-pi/2, pi/2], the period of an undirected box axis."""
    d = np.asarray(d, dtype=np.float64)
    r = d - PI * np.floor(d / PI + 0.5)  # [-pi/2, pi/2)
    return np.where(r <= -PI / 2, r + PI, r)


def canonical(cx, cy, w, h, theta):
    """Swap w/h where needed so that w >= h, and wrap theta into [0, pi)."""
    w = np.asarray(w, dtype=np.float64)
    h = np.asarray(h, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    swap = h > w
    w2 = np.where(swap, h, w)
    h2 = np.where(swap, w, h)
    t2 = wrap_angle_pi(np.where(swap, theta + PI / 2, theta))
    return cx, cy, w2, h2, t2


def corners(boxes):
    """(N,5) boxes -> (N,4,2) corners in counter-clockwise order (in a y-up sense)."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    c, s = np.cos(b[:, 4]), np.sin(b[:, 4])
    hw, hh = b[:, 2] / 2, b[:, 3] / 2
    ux = np.stack([c * hw, s * hw], axis=1)  # half long axis
    uy = np.stack([-s * hh, c * hh], axis=1)  # half short axis
    ctr = b[:, :2]
    return np.stack([ctr - ux - uy, ctr + ux - uy, ctr + ux + uy, ctr - ux + uy], axis=1)


def _clip(subject, clipper):
    """Sutherland-Hodgman: clip convex polygon `subject` (M,2) by convex `clipper` (4,2)."""
    out = subject
    n = len(clipper)
    # orientation of the clipper decides which side is inside
    area2 = np.sum(clipper[:, 0] * np.roll(clipper[:, 1], -1) - np.roll(clipper[:, 0], -1) * clipper[:, 1])
    sign = 1.0 if area2 >= 0 else -1.0
    for i in range(n):
        if len(out) == 0:
            break
        a, b = clipper[i], clipper[(i + 1) % n]
        ex, ey = b[0] - a[0], b[1] - a[1]
        side = sign * (ex * (out[:, 1] - a[1]) - ey * (out[:, 0] - a[0]))
        new = []
        m = len(out)
        for j in range(m):
            p, q = out[j], out[(j + 1) % m]
            sp, sq = side[j], side[(j + 1) % m]
            if sp >= 0:
                new.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                new.append(p + t * (q - p))
        out = np.array(new) if new else np.zeros((0, 2))
    return out


def _area(poly):
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))


def rotated_iou(b1, b2) -> float:
    """Exact IoU of two oriented boxes by convex polygon clipping in float64.

    Both boxes are shifted by their common midpoint first (precision far from the origin), sizes
    are clamped to >= 1e-6 and a zero union gives 0.
    """
    b1 = np.array(b1, dtype=np.float64).reshape(5)
    b2 = np.array(b2, dtype=np.float64).reshape(5)
    mid = (b1[:2] + b2[:2]) / 2
    b1[:2] -= mid
    b2[:2] -= mid
    b1[2:4] = np.maximum(b1[2:4], 1e-6)
    b2[2:4] = np.maximum(b2[2:4], 1e-6)
    p1, p2 = corners(b1)[0], corners(b2)[0]
    inter = _area(_clip(p1, p2))
    a1, a2 = b1[2] * b1[3], b2[2] * b2[3]
    union = a1 + a2 - inter
    if union <= 0:
        return 0.0
    return float(min(max(inter / union, 0.0), 1.0))


def approx_iou(b1, b2) -> float:
    """The paper's IoU* = IoU_hbb * (1 - dtheta/pi), read as Rust `vision::iou` reads it: IoU_hbb of the two
    canonical boxes taken as unrotated (cx, cy, w, h) rectangles, dtheta folded into [0, pi/2] (so 1 and
    179 deg are 2 deg apart). Zero-size or non-finite boxes give 0."""
    a = np.stack(canonical(*np.array(b1, dtype=np.float64).reshape(5)))
    b = np.stack(canonical(*np.array(b2, dtype=np.float64).reshape(5)))
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))) or a[2] * a[3] <= 0 or b[2] * b[3] <= 0:
        return 0.0
    ix = max(0.0, min(a[0] + a[2] / 2, b[0] + b[2] / 2) - max(a[0] - a[2] / 2, b[0] - b[2] / 2))
    iy = max(0.0, min(a[1] + a[3] / 2, b[1] + b[3] / 2) - max(a[1] - a[3] / 2, b[1] - b[3] / 2))
    inter = ix * iy
    union = a[2] * a[3] + b[2] * b[3] - inter
    hbb = 0.0 if union <= 0 else min(max(inter / union, 0.0), 1.0)
    return float(hbb * (1 - float(angle_error(a[4], b[4])) / PI))


IOU = {"exact": rotated_iou, "approx": approx_iou}


def angle_error(t1, t2):
    """Unsigned angle difference between undirected axes, in [0, pi/2]."""
    return np.abs(wrap_residual(np.asarray(t1) - np.asarray(t2)))
