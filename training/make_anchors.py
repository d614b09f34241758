"""k-means (1 - IoU distance, YOLOv2) of the training boxes' (w, h) -> the 9 anchor sizes (json)."""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None) -> int:
    import numpy as np

    from aerograsp_train.anchors import kmeans_sizes

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default=os.path.join(HERE, "data", "train"))
    ap.add_argument("--out", default=os.path.join(HERE, "data", "anchors_kmeans.json"))
    ap.add_argument("--max-shards", type=int, default=4)
    args = ap.parse_args(argv)
    files = sorted(glob.glob(os.path.join(args.data, "shard_*", "labels.json")))[: args.max_shards]
    wh = [b[2:4] for f in files for it in json.load(open(f))["images"] for b in it["boxes"]]
    if len(wh) < 9:
        print(f"make_anchors: only {len(wh)} boxes in {args.data}", file=sys.stderr)
        return 1
    sizes = kmeans_sizes(np.array(wh))
    with open(args.out, "w") as f:
        json.dump(dict(sizes_px=sizes, n_boxes=len(wh), shards=[os.path.basename(os.path.dirname(x)) for x in files]), f, indent=1)
    print(json.dumps(dict(sizes_px=sizes, n_boxes=len(wh))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
