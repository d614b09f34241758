"""Generates tests/fixtures/vision/iou_pairs.json: oriented-box pairs with their IoU by shapely.

The Rust test `tests/vision_iou_shapely.rs` checks the exact rotated IoU against these values
(within 1e-6), so CI needs neither Python nor a binary. Boxes are (cx, cy, w, h, theta_rad) with
the crate's convention (corners c ± w/2·u ± h/2·v, u = (cos θ, sin θ), v = (−sin θ, cos θ)).
shapely is evaluated on coordinates relative to the pair's centre midpoint: IoU does not change
under translation, and this keeps shapely's own answer exact for the far-from-origin pairs (the
Rust side gets the absolute coordinates). Cases: random pairs at several scales, identical
boxes, equivalent parametrizations, shared edges and corners, nested, zero size, far from origin.

    .venv/bin/python tests/py/gen_iou_pairs.py tests/fixtures/vision/iou_pairs.json
"""

import json
import math
import sys

import numpy as np
from shapely.geometry import Polygon


def corners(b, ox=0.0, oy=0.0):
    cx, cy, w, h, t = b
    c, s = math.cos(t), math.sin(t)
    ux, uy = c * w / 2, s * w / 2
    vx, vy = -s * h / 2, c * h / 2
    x, y = cx - ox, cy - oy
    return [(x + ux + vx, y + uy + vy), (x - ux + vx, y - uy + vy), (x - ux - vx, y - uy - vy), (x + ux - vx, y + uy - vy)]


def iou(a, b):
    if a[2] * a[3] == 0 or b[2] * b[3] == 0:
        return 0.0
    ox, oy = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2
    pa, pb = Polygon(corners(a, ox, oy)), Polygon(corners(b, ox, oy))
    inter = pa.intersection(pb).area
    union = pa.area + pb.area - inter
    return 0.0 if union <= 0 else inter / union


def main() -> None:
    out = sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/vision/iou_pairs.json"
    rng = np.random.default_rng(2026)
    pairs = []

    def add(kind, a, b):
        a, b = [float(v) for v in a], [float(v) for v in b]
        pairs.append({"kind": kind, "a": a, "b": b, "iou": iou(a, b)})

    for scale in (1.0, 30.0, 400.0):
        for _ in range(60):
            a = [rng.uniform(-1, 1) * scale, rng.uniform(-1, 1) * scale, rng.uniform(0.1, 1) * scale,
                 rng.uniform(0.05, 1) * scale, rng.uniform(0, math.pi)]
            b = [a[0] + rng.normal() * 0.4 * scale, a[1] + rng.normal() * 0.4 * scale,
                 rng.uniform(0.1, 1) * scale, rng.uniform(0.05, 1) * scale, rng.uniform(-math.pi, 2 * math.pi)]
            add("random", a, b)
    for t in (0.0, 0.3, math.pi / 4, math.pi / 2, 2.5):
        a = [100.0, 50.0, 40.0, 12.0, t]
        add("identical", a, a)
        add("equivalent", a, [100.0, 50.0, 12.0, 40.0, t + math.pi / 2])
        add("equivalent", a, [100.0, 50.0, 40.0, 12.0, t + math.pi])
        add("near_identical", a, [100.0 + 1e-7, 50.0, 40.0, 12.0, t + 1e-9])
    # Shared edges and corners, axis-aligned and rotated.
    add("shared_edge", [0, 0, 10, 10, 0], [10, 0, 10, 10, 0])
    add("shared_edge", [0, 0, 10, 10, 0], [5, 0, 10, 10, 0])
    add("shared_edge", [0, 0, 10, 10, 0], [0, 5, 10, 20, 0])
    add("shared_corner", [0, 0, 10, 10, 0], [10, 10, 10, 10, 0])
    t = 0.7
    d = (10 * math.cos(t), 10 * math.sin(t))
    add("shared_edge", [3, 4, 10, 6, t], [3 + d[0], 4 + d[1], 10, 6, t])
    add("shared_edge", [3, 4, 10, 6, t], [3 + d[0] / 2, 4 + d[1] / 2, 10, 6, t])
    add("collinear_edge", [0, 0, 20, 4, 0], [5, 1, 6, 2, 0])
    add("nested", [0, 0, 100, 50, 0.2], [1, 2, 10, 5, 1.0])
    add("cross", [0, 0, 20, 2, 0], [0, 0, 20, 2, math.pi / 2])
    add("octagon", [0, 0, 10, 10, 0], [0, 0, 10, 10, math.pi / 4])
    add("disjoint", [0, 0, 10, 10, 0.4], [50, 50, 10, 10, 0.1])
    add("seam", [200, 100, 60, 10, math.radians(1)], [200, 100, 60, 10, math.radians(179)])
    for z in ([0, 0, 0, 10, 0], [0, 0, 10, 0, 0.5], [0, 0, 0, 0, 0]):
        add("zero_size", z, [0, 0, 10, 10, 0])
        add("zero_size", z, z)
    add("tiny", [1e-3, 2e-3, 1e-3, 4e-4, 0.3], [1.2e-3, 2e-3, 1e-3, 4e-4, 0.5])
    for far in (1e5, 1e6, 3e7):
        a = [far + 3, -far + 1, 40, 12, 0.5]
        add("far", a, [far + 6, -far - 2, 35, 15, 1.1])
        add("far_identical", a, a)
        add("far_shared_edge", [far, far, 10, 10, 0], [far + 10, far, 10, 10, 0])
        add("far_shared_edge", [far, far, 10, 10, 0], [far + 5, far, 10, 10, 0])
    with open(out, "w") as f:
        json.dump({"generator": "tests/py/gen_iou_pairs.py", "shapely": __import__("shapely").__version__,
                   "pairs": pairs}, f, indent=0)
        f.write("\n")
    print(f"{len(pairs)} pairs -> {out}")


if __name__ == "__main__":
    main()
