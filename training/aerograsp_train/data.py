"""Training batches: shard index, crops, flips, and SqueezeDet-style anchor matching by exact IoU.

Crops: most steps train on 160x288 crops whose offsets are multiples of the network stride (16), so a
crop's feature cells are exactly the full image's cells and the anchors (at the network's own
receptive-field centres, see anchors.py) are translation-invariant; a crop costs ~45 % of a full
frame. A crop must contain every box of its image whole; images where that is impossible (large
or spread-out bottles) are used in the full-frame steps, which every `full_every`-th step is.

Matching (SqueezeDet, `imdb.read_batch`): each GT, in order, takes the unclaimed anchor of highest
IoU (exact polygon IoU here, via shapely), falling back to the nearest anchor by (cx, cy, w, h)
distance when no anchor overlaps. Ours on top: anchors with IoU >= `extra_pos_iou` (at most
`max_extra` per GT) are positives too, since few steps can be afforded and one positive among 29k
anchors is a thin signal. Targets: v_x = (cx - cx_a)/w_a, v_y = (cy - cy_a)/h_a, v_w = log(w/w_a),
v_h = log(h/h_a), v_theta = wrap(theta - theta_a) into (-pi/2, pi/2].
"""

from __future__ import annotations

import glob
import json
import os

import numpy as np
import shapely
from PIL import Image

from . import anchors as A
from .geometry import corners, wrap_residual

CROP_HW = (160, 288)
# A bottle with less than this share of its silhouette in view (scene.visible_fractions) is VOC's
# "difficult": neither a positive nor background in training, ignored by the AP.
VISIBLE_MIN = 0.5


def difficult_mask(bottles, n_boxes: int) -> np.ndarray:
    """Per box: hidden behind something for more than half its silhouette. Labels rendered before the
    visibility was recorded (and the SITL shards, whose one bottle nothing can stand in front of) have
    no `visible_frac`, so every box counts."""
    out = np.zeros(n_boxes, dtype=bool)
    for i, b in enumerate((bottles or [])[:n_boxes]):
        v = (b or {}).get("visible_frac")
        out[i] = v is not None and v < VISIBLE_MIN
    return out


class ShardIndex:
    """All finished shards of a split (labels.json present); `refresh()` picks up new ones."""

    def __init__(self, root: str):
        self.root = root
        self.shards: set[str] = set()
        self.items: list[dict] = []
        self.refresh()

    def refresh(self) -> int:
        new = 0
        for f in sorted(glob.glob(os.path.join(self.root, "shard_*", "labels.json"))):
            d = os.path.dirname(f)
            if d in self.shards:
                continue
            meta = json.load(open(f))
            for it in meta["images"]:
                boxes = np.array(it["boxes"], dtype=np.float64).reshape(-1, 5)
                self.items.append(dict(path=os.path.join(d, it["file"]), boxes=boxes,
                                       valid=np.array(it["angle_valid"], dtype=bool),
                                       difficult=difficult_mask(it.get("bottles"), len(boxes)),
                                       bottles=it.get("bottles"), camera=it.get("camera")))
            self.shards.add(d)
            new += 1
        return new


def spread(items: list, n: int, start: int = 0) -> list:
    """At most n of `items`, evenly spaced from `start` (calibration images drawn across every shard)."""
    return items[start:: max(1, len(items) // max(1, n))][:n]


def load_image(path: str) -> np.ndarray:
    """JPEG -> float32 CHW normalised as the contract's input."""
    img = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32) / 255.0
    img = (img - np.array(A.MEAN, dtype=np.float32)) / np.array(A.STD, dtype=np.float32)
    return np.ascontiguousarray(img.transpose(2, 0, 1))


def aabb(boxes: np.ndarray) -> np.ndarray:
    c = corners(boxes)
    return np.concatenate([c.min(axis=1), c.max(axis=1)], axis=1)


def crop_offsets(boxes: np.ndarray, crop_hw=CROP_HW, full_hw=A.IMAGE_HW) -> list[tuple[int, int]]:
    """All stride-aligned (oy, ox) whose crop contains every box whole."""
    ch, cw = crop_hw
    H, W = full_hw
    oys = range(0, H - ch + 1, A.STRIDE)
    oxs = range(0, W - cw + 1, A.STRIDE)
    if len(boxes) == 0:
        return [(oy, ox) for oy in oys for ox in oxs]
    bb = aabb(boxes)
    return [(oy, ox) for oy in oys for ox in oxs
            if bb[:, 0].min() >= ox and bb[:, 2].max() <= ox + cw and bb[:, 1].min() >= oy and bb[:, 3].max() <= oy + ch]


class Matcher:
    """Anchor polygons for one input size, and the SqueezeDet matching against them."""

    def __init__(self, sizes_px, hw, extra_pos_iou=0.5, max_extra=6, near_iou=0.3, min_pos=1, fine=False):
        self.fh, self.fw = A.grid_size(*hw)
        # with a fine-level head, the smallest sizes again at stride 8, after the coarse anchors
        self.anchors = np.concatenate([A.train_anchors(*lv).reshape(-1, 5) for lv in A.levels(sizes_px, hw, fine)])
        self.polys = shapely.polygons(corners(self.anchors))
        self.radius = 0.5 * np.hypot(self.anchors[:, 2], self.anchors[:, 3])
        self.extra_pos_iou = extra_pos_iou
        self.max_extra = max_extra
        self.near_iou = near_iou
        self.min_pos = min_pos
        self.n_exact = 160

    def ious(self, box) -> tuple[np.ndarray, np.ndarray]:
        """(candidate anchor indices, their exact IoU with `box`)."""
        r = 0.5 * np.hypot(box[2], box[3])
        d = np.hypot(self.anchors[:, 0] - box[0], self.anchors[:, 1] - box[1])
        cand = np.nonzero(d < r + self.radius)[0]
        if len(cand) == 0:
            return cand, np.zeros(0)
        if len(cand) > self.n_exact:
            # exact IoU only for the best n_exact by the paper's IoU* (axis IoU x (1 - dtheta/pi), wrapped)
            a = self.anchors[cand]
            iw = np.clip(np.minimum(a[:, 0] + a[:, 2] / 2, box[0] + box[2] / 2) - np.maximum(a[:, 0] - a[:, 2] / 2, box[0] - box[2] / 2), 0, None)
            ih = np.clip(np.minimum(a[:, 1] + a[:, 3] / 2, box[1] + box[3] / 2) - np.maximum(a[:, 1] - a[:, 3] / 2, box[1] - box[3] / 2), 0, None)
            ia = iw * ih / (a[:, 2] * a[:, 3] + box[2] * box[3] - iw * ih)
            dth = np.abs(wrap_residual(a[:, 4] - box[4]))
            approx = ia * (1 - dth / np.pi)
            cand = cand[np.argsort(-approx)[: self.n_exact]]
        g = shapely.polygons(corners(box)[0])
        inter = shapely.area(shapely.intersection(g, self.polys[cand]))
        union = box[2] * box[3] + self.anchors[cand, 2] * self.anchors[cand, 3] - inter
        return cand, inter / np.maximum(union, 1e-9)

    def match(self, boxes: np.ndarray, valid: np.ndarray, difficult: np.ndarray | None = None):
        """-> pos (N_anchor,) bool, target (N_anchor,5), theta_mask (N_anchor,), gt index (N_anchor,) (-1 none),
        near (N_anchor,) bool: not positive but IoU >= near_iou with some GT (kept out of hard-negative mining,
        where they would fight the positives beside them; NMS removes them at inference),
        ignore (N_anchor,) bool: IoU >= near_iou with a difficult GT and not a positive of another GT
        (out of every confidence term: the box is right there, but so little of it shows that neither
        "bottle" nor "background" is a fair target)."""
        n = len(self.anchors)
        pos = np.zeros(n, dtype=bool)
        tgt = np.zeros((n, 5), dtype=np.float32)
        tmask = np.zeros(n, dtype=np.float32)
        gti = np.full(n, -1, dtype=np.int64)
        near = np.zeros(n, dtype=bool)
        ignore = np.zeros(n, dtype=bool)
        if difficult is None:
            difficult = np.zeros(len(boxes), dtype=bool)
        for gi, (b, v) in enumerate(zip(boxes, valid)):
            cand, iou = self.ious(b)
            if difficult[gi]:
                ignore[cand[iou >= self.near_iou]] = True
                continue
            near[cand[iou >= self.near_iou]] = True
            order = np.argsort(-iou)
            chosen = []
            for j in order:
                if iou[j] <= 0:
                    break
                if not pos[cand[j]]:
                    chosen.append(cand[j])
                    break
            if not chosen:
                dist = np.sum((self.anchors[:, :4] - b[None, :4]) ** 2, axis=1)
                dist[pos] = np.inf
                chosen.append(int(np.argmin(dist)))
            extra = [cand[j] for j in order[: self.max_extra + 1] if iou[j] >= self.extra_pos_iou and not pos[cand[j]]]
            # A bottle under ~20 px overlaps no stride-16 anchor by 0.5, so it had one positive where a
            # large one has five or six (ATSS's argument): top it up with its next best overlapping anchors.
            picked = list(dict.fromkeys(chosen + extra))
            for j in order:
                if len(picked) >= self.min_pos or iou[j] <= 0:
                    break
                if not pos[cand[j]] and cand[j] not in picked:
                    picked.append(cand[j])
            for a in picked:
                an = self.anchors[a]
                pos[a] = True
                gti[a] = gi
                tgt[a] = [(b[0] - an[0]) / an[2], (b[1] - an[1]) / an[3], np.log(b[2] / an[2]), np.log(b[3] / an[3]),
                          wrap_residual(b[4] - an[4])]
                tmask[a] = float(v)
        return pos, tgt, tmask, gti, near & ~pos, ignore & ~pos


def flip_boxes(boxes: np.ndarray, width: int) -> np.ndarray:
    b = boxes.copy()
    b[:, 0] = width - b[:, 0]
    b[:, 4] = np.mod(np.pi - b[:, 4], np.pi)
    return b


class BatchMaker:
    """Draws batches (crop or full frame) with targets laid out as the head's (K, Fh, Fw) anchors, or,
    with the fine level, flat over Matcher's anchor list (loss.flatten_preds's order either way)."""

    def __init__(self, index: ShardIndex, sizes_px, batch: int, seed: int, full_every: int = 4, min_pos: int = 1,
                 fine: bool = False):
        self.index = index
        self.batch = batch
        self.seed = seed
        self.full_every = full_every
        self.fine = fine
        self.m_crop = Matcher(sizes_px, CROP_HW, min_pos=min_pos, fine=fine)
        self.m_full = Matcher(sizes_px, A.IMAGE_HW, min_pos=min_pos, fine=fine)

    def make(self, step: int):
        self.rng = np.random.default_rng([self.seed, step])  # a resumed run draws what it would have
        full = self.full_every > 0 and step % self.full_every == self.full_every - 1
        m = self.m_full if full else self.m_crop
        hw = A.IMAGE_HW if full else CROP_HW
        imgs, poss, tgts, tms, gts, nears, ignores = [], [], [], [], [], [], []
        tries = 0
        while len(imgs) < self.batch:
            tries += 1
            it = self.index.items[self.rng.integers(len(self.index.items))]
            boxes, valid = it["boxes"], it["valid"]
            difficult = it.get("difficult")
            img = load_image(it["path"])
            if self.rng.random() < 0.5:
                img = img[:, :, ::-1]
                boxes = flip_boxes(boxes, A.IMAGE_HW[1])
            if not full:
                offs = crop_offsets(boxes)
                if not offs:
                    if tries > 50 * self.batch:
                        raise RuntimeError("data: no image fits a crop; is the index empty of small bottles?")
                    continue
                oy, ox = offs[self.rng.integers(len(offs))]
                img = img[:, oy:oy + hw[0], ox:ox + hw[1]]
                boxes = boxes.copy()
                boxes[:, 0] -= ox
                boxes[:, 1] -= oy
            pos, tgt, tm, gti, near, ign = m.match(boxes, valid, difficult)
            nears.append(near)
            ignores.append(ign)
            imgs.append(np.ascontiguousarray(img))
            poss.append(pos)
            tgts.append(tgt)
            tms.append(tm)
            gts.append((gti, boxes))
        k, fh, fw = A.K, m.fh, m.fw
        layout = (len(m.anchors),) if self.fine else (k, fh, fw)

        def grid(x, extra=()):
            return np.stack(x).reshape(self.batch, *layout, *extra)

        return dict(
            image=np.stack(imgs),
            pos=grid(poss),
            target=grid(tgts, (5,)),
            theta_mask=grid(tms),
            near=grid(nears),
            ignore=grid(ignores),
            gt=gts,
            anchors=m.anchors.reshape(*layout, 5),
            full=full,
        )
