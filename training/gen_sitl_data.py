"""Render training shards from the SITL world itself (sitl/aerograsp_sitl), labelled by its ground truth.

Why: the detector must find the bottle in the simulator's camera frames, and the procedural scenes of
gen_data.py never show that exact bottle, cube, checkerboard floor and lighting. These shards show the
SITL scene from random poses around the bottle, with the SITL camera path (World.render_rgbd) and the
oriented box from aerograsp_sitl.camera_truth (the same label convention as gen_data.py).

What is kept: frames where the bottle is fully visible (one box), and frames where no part of the bottle
is in the image (no box: the floor and cube as negatives). Frames with a partly visible bottle are
dropped, as gen_data.py never makes them either. Poses are random draws from the shard seed (seeds
700000 + shard, never used by gen_data.py or by sitl/eval_camera_detection.py, whose pose set is a
deterministic Halton grid with tilts 0/30/60 deg); every image records its pose.

    MUJOCO_GL=egl training/.venv/bin/python training/gen_sitl_data.py --first 0 --shards 8

Writes training/data/train/shard_sitl_NNNNN/{img_XXXX.jpg, labels.json}; the training run picks new
shards up by itself (ShardIndex.refresh).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(ROOT, "sitl"))

SEED_BASE = 700000
PARAMS = dict(
    bottle_tilt_deg=(-75.0, 75.0), target_yaw_deg=(0.0, 360.0), camera_pitch_deg=(15.0, 45.0),
    distance_m=(0.5, 3.2), elevation_offset_deg=(-15.0, 15.0), height_m=(0.4, 2.2),
    yaw_offset_deg=(-45.0, 45.0), p_look_away=0.12, worlds_per_shard=10, jpeg_q=(80, 97),
)


def shard(split_dir: str, index: int, n: int) -> None:
    import numpy as np
    from PIL import Image

    import eval_camera_detection as ev
    from aerograsp_sitl import camera_truth as ct
    from aerograsp_sitl.world import World

    seed = SEED_BASE + index
    rng = np.random.default_rng(seed)
    out_dir = os.path.join(split_dir, f"shard_sitl_{index:05d}")
    os.makedirs(out_dir, exist_ok=True)
    u = lambda key: float(rng.uniform(*PARAMS[key]))  # noqa: E731
    images, tries = [], 0
    per_world = math.ceil(n / PARAMS["worlds_per_shard"])
    while len(images) < n and tries < 6 * n:
        cfg = {"bottle_tilt_deg": u("bottle_tilt_deg"), "target_yaw_deg": u("target_yaw_deg"),
               "camera_pitch_deg": u("camera_pitch_deg"), "depth_noise": False}
        world = World(cfg, seed=int(rng.integers(1 << 31)))
        try:
            with ct.BottleTruth(world) as truth:
                kept_here = 0
                while kept_here < per_world and len(images) < n and tries < 6 * n:
                    tries += 1
                    d = u("distance_m")
                    elev = math.radians(cfg["camera_pitch_deg"] + u("elevation_offset_deg"))
                    h = min(max(ev.BOTTLE_MID_HEIGHT_M + d * math.tan(elev), PARAMS["height_m"][0]),
                            PARAMS["height_m"][1])
                    yaw_off = u("yaw_offset_deg")
                    if rng.random() < PARAMS["p_look_away"]:
                        yaw_off = float(rng.choice([-1, 1]) * rng.uniform(70, 180))
                    pose = ev.Pose(len(images), cfg["bottle_tilt_deg"], cfg["camera_pitch_deg"], d, h,
                                   float(rng.uniform(0, 360)), yaw_off)
                    ev.place_vehicle(world, pose)
                    box = truth.box()
                    rgb, _, _ = world.render_rgbd()
                    mask = truth.bottle_mask()
                    if box.fully_visible:
                        boxes, valid = [[box.cx, box.cy, box.w, box.h, box.theta_rad]], [bool(box.angle_valid)]
                    elif not mask.any() and not box.in_frame:
                        boxes, valid = [], []
                    else:
                        continue  # partly visible: no honest label either way
                    name = f"img_{len(images):04d}.jpg"
                    Image.fromarray(rgb).save(os.path.join(out_dir, name),
                                              quality=int(rng.integers(*PARAMS["jpeg_q"])))
                    images.append(dict(file=name, seed=[seed, len(images)], boxes=boxes, angle_valid=valid,
                                       world=cfg, pose=pose.as_dict()))
                    kept_here += 1
        finally:
            world.close()
    meta = dict(split="train", shard=f"sitl_{index:05d}", shard_seed=seed, n=len(images), params=PARAMS,
                source="sitl/aerograsp_sitl World.render_rgbd + camera_truth", images=images)
    tmp = os.path.join(out_dir, "labels.json.tmp")
    with open(tmp, "w") as f:
        json.dump(meta, f)
    os.replace(tmp, os.path.join(out_dir, "labels.json"))  # the index only sees finished shards
    print(f"shard_sitl_{index:05d}: {len(images)} images "
          f"({sum(1 for it in images if it['boxes'])} with the bottle), {tries} poses tried", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--per-shard", type=int, default=250)
    ap.add_argument("--out", default=os.path.join(HERE, "data", "train"))
    args = ap.parse_args(argv)
    for i in range(args.first, args.first + args.shards):
        if os.path.exists(os.path.join(args.out, f"shard_sitl_{i:05d}", "labels.json")):
            continue
        shard(args.out, i, args.per_shard)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
