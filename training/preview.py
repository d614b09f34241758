"""Draw the labelled boxes of a few rendered images into PNGs (to check labels by eye): red, yellow when
the angle is masked, magenta when the bottle is mostly hidden (VOC's "difficult", data.VISIBLE_MIN)."""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
    from PIL import Image, ImageDraw

    from aerograsp_train.data import difficult_mask
    from aerograsp_train.geometry import corners

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("shard_dir")
    ap.add_argument("out_png")
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--first", type=int, default=0)
    args = ap.parse_args(argv)
    meta = json.load(open(os.path.join(args.shard_dir, "labels.json")))
    ims = meta["images"][args.first:args.first + args.n]
    cols = 3
    sheet = Image.new("RGB", (424 * cols, 240 * ((len(ims) + cols - 1) // cols)))
    for k, it in enumerate(ims):
        im = Image.open(os.path.join(args.shard_dir, it["file"])).convert("RGB")
        dr = ImageDraw.Draw(im)
        hidden = difficult_mask(it.get("bottles"), len(it["boxes"]))
        for b, v, h in zip(it["boxes"], it["angle_valid"], hidden):
            c = corners(b)[0]
            dr.polygon([tuple(p) for p in c], outline=(255, 0, 255) if h else (255, 0, 0) if v else (255, 255, 0))
            dr.line([tuple(c[0]), tuple(c[1])], fill=(0, 255, 255))
        sheet.paste(im, (424 * (k % cols), 240 * (k // cols)))
    sheet.save(args.out_png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
