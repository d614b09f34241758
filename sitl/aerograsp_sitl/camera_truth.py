"""Ground truth for the detector on the SITL camera: the oriented box of the sim's bottle in a frame.

Why here: the goal "the bottle is detected in every frame where it is fully visible" needs, for each
rendered frame, the box the detector should have found and whether the bottle was fully visible.
Both come from the simulator's own state — the bottle's geoms in the MuJoCo model, posed by the
current MjData — projected with the intrinsics and camera pose that ``World.render_rgbd`` (and so
camera.FrameServer) renders with. Nothing here is learned or read back from the detector.

The box follows the training labels' convention (training/aerograsp_train/scene.py, re-derived here
because sitl/ and training/ have separate venvs): the outline points of every visible bottle geom
(two end circles per cylinder) are projected; the box is aligned with the projected bottle axis
(base centre to top centre), sized to the points' extent along and across it; ``w`` is the long
side and ``theta_rad`` in [0, pi) is its angle from image +x towards +y (y down); the angle is
masked (``angle_valid`` False) when w/h < ANGLE_MIN_ASPECT. Pixel coordinates are continuous, with
pixel (row i, col j) covering [j, j+1] x [i, i+1] — the training labels' and the anchors' frame;
``World.intrinsics`` puts pixel centres at whole numbers (librealsense), so u here = its u + 0.5.

"Fully visible" (``BottleBox.fully_visible``), the measurement's denominator, means all of:

* in front: every outline point is more than MIN_DEPTH_M ahead of the camera;
* in frame: every projected outline point lies inside the image with a MARGIN_PX (2 px) margin;
* not occluded: at least MIN_VISIBLE_FRACTION (90 %) of the pixels whose centres fall inside the
  bottle's projected silhouette (the union of each geom's projected convex hull) show a bottle geom
  in a segmentation render of the same camera (``SegmentationRenderer``, MuJoCo's ID-colour pass).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import mujoco
import numpy as np
import shapely
from shapely.geometry import MultiPoint, Polygon
from shapely.ops import unary_union

from .world import OffscreenCamera

ANGLE_MIN_ASPECT = 1.2
MARGIN_PX = 2.0
MIN_DEPTH_M = 0.05
MIN_VISIBLE_FRACTION = 0.9
CIRCLE_POINTS = 32


@dataclass(frozen=True)
class BottleBox:
    """The bottle's ground-truth oriented box in one frame, and how visible the bottle is."""

    cx: float
    cy: float
    w: float
    h: float
    theta_rad: float
    angle_valid: bool
    in_front: bool
    in_frame: bool
    # share of the silhouette's pixels that show the bottle; None when not measured (no
    # segmentation given, or the bottle is not in front of the camera)
    visible_fraction: Optional[float]
    silhouette_px: int

    @property
    def fully_visible(self) -> bool:
        return (self.in_front and self.in_frame and self.visible_fraction is not None
                and self.visible_fraction >= MIN_VISIBLE_FRACTION)

    @property
    def corners(self) -> np.ndarray:
        return box_corners(self.cx, self.cy, self.w, self.h, self.theta_rad)

    @property
    def polygon(self) -> Polygon:
        return Polygon(self.corners)

    def as_dict(self) -> dict:
        return {"cx": self.cx, "cy": self.cy, "w": self.w, "h": self.h, "theta_rad": self.theta_rad,
                "theta_deg": math.degrees(self.theta_rad), "angle_valid": self.angle_valid,
                "in_front": self.in_front, "in_frame": self.in_frame,
                "visible_fraction": self.visible_fraction, "silhouette_px": self.silhouette_px,
                "fully_visible": self.fully_visible}


def box_corners(cx: float, cy: float, w: float, h: float, theta_rad: float) -> np.ndarray:
    """The four corners (4, 2) of an oriented box, in order around it."""
    d = np.array([math.cos(theta_rad), math.sin(theta_rad)])
    n = np.array([-d[1], d[0]])
    c = np.array([cx, cy])
    return np.array([c + s * w / 2 * d + t * h / 2 * n
                     for s, t in ((1, 1), (-1, 1), (-1, -1), (1, -1))])


def oriented_box(uv: np.ndarray, base_uv: np.ndarray, top_uv: np.ndarray) -> tuple:
    """(cx, cy, w, h, theta_rad, angle_valid) of points ``uv`` (N, 2) in a box aligned with the
    image direction base -> top: the training labels' rule (scene.py ``_label``)."""
    d = np.asarray(top_uv, dtype=float) - np.asarray(base_uv, dtype=float)
    norm = float(np.linalg.norm(d))
    d = d / norm if norm > 1e-6 else np.array([1.0, 0.0])  # seen end-on: any axis will do
    n = np.array([-d[1], d[0]])
    a, b = uv @ d, uv @ n
    la, lb = float(a.max() - a.min()), float(b.max() - b.min())
    c = (a.max() + a.min()) / 2 * d + (b.max() + b.min()) / 2 * n
    theta = math.atan2(d[1], d[0])
    if la >= lb:
        w, h = la, lb
    else:
        w, h, theta = lb, la, theta + math.pi / 2
    theta %= math.pi
    return float(c[0]), float(c[1]), w, h, theta, bool(w / max(h, 1e-9) >= ANGLE_MIN_ASPECT)


def _enu_to_ned_rows(p: np.ndarray) -> np.ndarray:
    # world.enu_to_ned for an (N, 3) array (the same swap of x/y and negated z)
    return np.stack([p[:, 1], p[:, 0], -p[:, 2]], axis=1)


def bottle_geom_ids(world) -> list[int]:
    """The bottle's geoms that the camera draws (MuJoCo's default option shows groups 0-2)."""
    m = world.model
    bottle = m.body("bottle").id
    return [g for g in range(m.ngeom) if m.geom_bodyid[g] == bottle and m.geom_group[g] < 3]


def bottle_outline_world(world) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """(per visible geom its outline points (N, 3) NED, base centre NED, top centre NED) from the
    current MjData: a cylinder's two end circles, a box's eight corners."""
    m, d = world.model, world.data
    a = np.linspace(0.0, 2.0 * math.pi, CIRCLE_POINTS, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    parts = []
    for g in bottle_geom_ids(world):
        size = m.geom_size[g]
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER:
            r, half = float(size[0]), float(size[1])
            local = np.concatenate([np.column_stack([r * ring, np.full(len(ring), z)])
                                    for z in (-half, half)])
        elif m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX:
            local = np.array([[sx * size[0], sy * size[1], sz * size[2]]
                              for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        else:
            raise ValueError(f"camera truth: bottle geom '{m.geom(g).name}' has type "
                             f"{int(m.geom_type[g])}; only cylinders and boxes are outlined")
        R = d.geom_xmat[g].reshape(3, 3)
        parts.append(_enu_to_ned_rows(local @ R.T + d.geom_xpos[g]))
    if not parts:
        raise ValueError("camera truth: the model's bottle has no visible geoms")
    # the axis ends: the outline's extremes along the bottle body's own z axis
    body = m.body("bottle").id
    origin = d.xpos[body]
    axis = d.xmat[body].reshape(3, 3)[:, 2]
    pts_enu = _enu_to_ned_rows(np.concatenate(parts))  # the NED<->ENU map is its own inverse
    along = (pts_enu - origin) @ axis
    base = _enu_to_ned_rows((origin + along.min() * axis)[None])[0]
    top = _enu_to_ned_rows((origin + along.max() * axis)[None])[0]
    return parts, base, top


def project(world, p_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NED points (N, 3) -> (continuous pixel coordinates (N, 2), depth along the optical axis (N,))
    with the camera pose and intrinsics the world renders with."""
    intr = world.intrinsics()
    p_cam, R = world.camera_pose_ned()
    v = (np.atleast_2d(p_ned) - p_cam) @ R  # rows of R^T (p - p_cam)
    z = v[:, 2]
    zs = np.where(np.abs(z) > 1e-9, z, 1e-9)
    u = intr["fx"] * v[:, 0] / zs + intr["cx"] + 0.5
    w = intr["fy"] * v[:, 1] / zs + intr["cy"] + 0.5
    return np.stack([u, w], axis=1), z


def silhouette(world) -> Optional[Polygon]:
    """The bottle's projected outline (the union of each geom's projected convex hull, exact for a
    convex geom wholly in front of the camera); None when any part is not in front."""
    parts, _, _ = bottle_outline_world(world)
    hulls = []
    for p in parts:
        uv, z = project(world, p)
        if np.any(z <= MIN_DEPTH_M):
            return None
        hulls.append(MultiPoint([tuple(x) for x in uv]).convex_hull)
    return unary_union(hulls)


def pixels_inside(geom, width: int, height: int) -> np.ndarray:
    """Bool mask (height, width) of the pixels whose centres lie inside ``geom``."""
    mask = np.zeros((height, width), dtype=bool)
    if geom is None or geom.is_empty:
        return mask
    x0, y0, x1, y1 = geom.bounds
    j0, j1 = max(int(math.floor(x0)), 0), min(int(math.ceil(x1)), width)
    i0, i1 = max(int(math.floor(y0)), 0), min(int(math.ceil(y1)), height)
    if j0 >= j1 or i0 >= i1:
        return mask
    jj, ii = np.meshgrid(np.arange(j0, j1) + 0.5, np.arange(i0, i1) + 0.5)
    shapely.prepare(geom)
    mask[i0:i1, j0:j1] = shapely.contains_xy(geom, jj, ii)
    return mask


def bottle_box(world, geom_ids: Optional[np.ndarray] = None) -> BottleBox:
    """The ground-truth box of the bottle in the frame the world would render now.

    ``geom_ids`` is a segmentation of that frame (``SegmentationRenderer.geom_ids``); without it
    the occlusion check is not made and the result is never ``fully_visible``."""
    intr = world.intrinsics()
    width, height = int(intr["width"]), int(intr["height"])
    parts, base, top = bottle_outline_world(world)
    pts = np.concatenate(parts)
    uv, z = project(world, pts)
    ends, _ = project(world, np.stack([base, top]))
    in_front = bool(np.all(z > MIN_DEPTH_M))
    in_frame = in_front and bool(
        uv[:, 0].min() >= MARGIN_PX and uv[:, 1].min() >= MARGIN_PX
        and uv[:, 0].max() <= width - MARGIN_PX and uv[:, 1].max() <= height - MARGIN_PX)
    cx, cy, w, h, theta, angle_valid = oriented_box(uv, ends[0], ends[1])
    visible, n_sil = None, 0
    if in_front:
        sil = pixels_inside(silhouette(world), width, height)
        n_sil = int(sil.sum())
        if geom_ids is not None and n_sil > 0:
            if geom_ids.shape != (height, width):
                raise ValueError(f"camera truth: segmentation is {geom_ids.shape}, the camera "
                                 f"{height}x{width}")
            is_bottle = np.isin(geom_ids, bottle_geom_ids(world))
            visible = float((is_bottle & sil).sum()) / n_sil
    return BottleBox(cx, cy, w, h, theta, angle_valid, in_front, in_frame, visible, n_sil)


class SegmentationRenderer(OffscreenCamera):
    """Which geom each pixel of the D435 frame shows: MuJoCo's segmentation (ID-colour) pass from
    the world's camera, with the RGB-D renderer's scene options (world.OffscreenCamera). Usable
    only on the thread that created it."""

    def __init__(self, world):
        super().__init__(world, False, "camera truth: SegmentationRenderer")
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1

    def geom_ids(self, data: mujoco.MjData) -> np.ndarray:
        """(height, width) int32, rows top to bottom: the geom id each pixel shows, -1 for none."""
        self._draw(data)
        rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        mujoco.mjr_readPixels(rgb, None, self._rect, self._con)
        seg = rgb.astype(np.int64)
        seg = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16)  # segid + 1, 0 = background
        n = self._scene.ngeom
        lut = np.full(n + 1, -1, dtype=np.int32)
        for g in self._scene.geoms[:n]:
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM and g.segid + 1 <= n:
                lut[g.segid + 1] = g.objid
        out = lut[np.clip(seg, 0, n)]
        out[seg > n] = -1
        return np.ascontiguousarray(out[::-1])


class BottleTruth:
    """A world's bottle ground truth with its own segmentation renderer: ``box()`` for the frame
    the world would render now. Close it (or use it as a context manager) on the same thread."""

    def __init__(self, world):
        self.world = world
        self.renderer = SegmentationRenderer(world)

    def geom_ids(self) -> np.ndarray:
        return self.renderer.geom_ids(self.world.data)

    def bottle_mask(self, geom_ids: Optional[np.ndarray] = None) -> np.ndarray:
        ids = self.geom_ids() if geom_ids is None else geom_ids
        return np.isin(ids, bottle_geom_ids(self.world))

    def box(self, geom_ids: Optional[np.ndarray] = None) -> BottleBox:
        return bottle_box(self.world, self.geom_ids() if geom_ids is None else geom_ids)

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
