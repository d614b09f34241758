"""Render the synthetic training/test set in resumable shards (see training/README.md).

Each shard is training/data/<split>/shard_NNNNN/ with JPEGs and labels.json (written last, atomically,
so a shard with labels.json is done and is skipped on a rerun). Seeds: shard s of split `train` uses
seed 1000 + s, of split `test` 900000 + s, so test images never share a seed with training ones; split
`val` (800000 + s) is where post-processing settings are chosen, so the test split is only reported on.
Image i of a shard uses rng([shard_seed, i]); the shard seed also draws that shard's textures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

SPLIT_SEED = {"train": 1000, "val": 800000, "test": 900000}


def render_shard(out_dir: str, split: str, shard: int, n: int) -> int:
    import numpy as np

    from aerograsp_train import scene

    d = os.path.join(out_dir, split, f"shard_{shard:05d}")
    if os.path.exists(os.path.join(d, "labels.json")):
        return 0
    os.makedirs(d, exist_ok=True)
    seed = SPLIT_SEED[split] + shard
    sc = scene.ShardScene(seed)
    items = []
    try:
        for i in range(n):
            rng = np.random.default_rng([seed, i])
            rgb, lab = sc.render(rng)
            jpg, q = scene.encode_jpeg(rgb, rng)
            name = f"img_{i:04d}.jpg"
            with open(os.path.join(d, name), "wb") as f:
                f.write(jpg)
            lab["post"]["jpeg_q"] = q
            items.append(dict(file=name, seed=[seed, i], **lab))
    finally:
        sc.close()
    meta = dict(split=split, shard=shard, shard_seed=seed, n=n, params=scene.PARAMS, images=items)
    tmp = os.path.join(d, "labels.json.tmp")
    with open(tmp, "w") as f:
        json.dump(meta, f)
    os.replace(tmp, os.path.join(d, "labels.json"))
    return n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "data"))
    ap.add_argument("--split", choices=sorted(SPLIT_SEED), default="train")
    ap.add_argument("--shards", type=int, default=80, help="number of shards (train: 80 x 250 = 20k)")
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--per-shard", type=int, default=250)
    args = ap.parse_args(argv)
    t0 = time.time()
    done = 0
    for s in range(args.first, args.first + args.shards):
        t = time.time()
        k = render_shard(args.out, args.split, s, args.per_shard)
        done += k
        if k:
            print(f"{args.split} shard {s}: {k} images in {time.time() - t:.1f} s "
                  f"(total {done}, {time.time() - t0:.0f} s)", flush=True)
    print(f"{args.split}: rendered {done} new images in {time.time() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
