"""Fit the score calibration (aerograsp_train/calibrate.py) of an exported model on the validation split and
write it into its anchors.json: as `score_calibration`, or with `--iou approx` as `score_calibration_approx`.

The voter features (how many candidates overlap a kept box, and their score sum) depend on which IoU the
NMS and voting measure, so each IoU gets its own fit; the block of the other IoU is kept as it is. A true
positive is always one at exact IoU 0.5 (the AP's matching), whichever IoU the post-processing uses.

The model runs in onnxruntime with its raw scores (any calibration already in the file is left out), every
kept box of the post-processing (candidates from raw score 0.05) becomes one row: its features and whether
it is a true positive at IoU 0.5 (evaluate.py's greedy matching; boxes on mostly hidden bottles are left
out, as in the AP). Before the fit on all images it prints a held-out check, fitted on the even images and
scored on the odd ones and the other way round, AP@0.5 raw -> calibrated.

    training/.venv/bin/python training/calibrate.py                # models/, training/data/val
    training/.venv/bin/python training/calibrate.py --dry-run      # the check and the weights only
    training/.venv/bin/python training/calibrate.py --iou approx   # the block for config iou = "approx"

The file is rewritten only after a successful fit (a temporary file, then a rename).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)


def collect(onnx: str, anchors: dict, data: str, max_images: int, iou: str = "exact"):
    """Per image: (feature rows, TP flags, GT count) of the kept boxes at raw scores."""
    import numpy as np
    import onnxruntime as ort

    from aerograsp_train import calibrate as C
    from aerograsp_train import decode as D
    from aerograsp_train.data import ShardIndex, load_image
    from aerograsp_train.geometry import rotated_iou
    from evaluate import match_detections

    raw = D.without_calibration(anchors)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(onnx, so, providers=["CPUExecutionProvider"])
    images = []
    for it in ShardIndex(data).items[:max_images]:
        outs = sess.run(None, {"image": load_image(it["path"])[None]})
        preds = outs if len(outs) > 1 else outs[0]
        voted, raw_scores, counts, sums = D.kept_boxes(preds, raw, C.CANDIDATE_MIN_SCORE, iou=iou)
        rows, tps = [], []
        if len(voted):
            gts = it["boxes"]
            overlaps = np.array([[rotated_iou(v, g) for g in gts] for v in voted]).reshape(len(voted), len(gts))
            matched, _ = match_detections(overlaps, 0.5, difficult=it["difficult"])
            for n, m in enumerate(matched):
                if m is None:
                    continue
                rows.append(dict(C.feature_values(voted[n], raw_scores[n], counts[n], sums[n]), raw=float(raw_scores[n])))
                tps.append(m >= 0)
        images.append((rows, tps, int((~it["difficult"]).sum())))
    return images


def _ap(images, score_of) -> float:
    from evaluate import voc_ap

    sc = [score_of(r) for rows, _, _ in images for r in rows]
    tp = [t for _, tps, _ in images for t in tps]
    return voc_ap(sc, tp, sum(n for _, _, n in images))


def main(argv=None) -> int:
    from aerograsp_train import calibrate as C
    from aerograsp_train.decode import CALIBRATION_KEY

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--onnx", default=os.path.join(ROOT, "models", "rotation_squeezedet.onnx"))
    ap.add_argument("--anchors", default=os.path.join(ROOT, "models", "anchors.json"))
    ap.add_argument("--data", default=os.path.join(HERE, "data", "val"))
    ap.add_argument("--max-images", type=int, default=500)
    ap.add_argument("--iou", choices=sorted(CALIBRATION_KEY), default="exact",
                    help="the IoU of the NMS and voting the fit is for (config [vision] iou); picks the block written")
    ap.add_argument("--dry-run", action="store_true", help="print the check and the weights, write nothing")
    args = ap.parse_args(argv)

    with open(args.anchors) as f:
        anchors = json.load(f)
    images = collect(args.onnx, anchors, args.data, args.max_images, args.iou)
    names = list(C.FEATURES)

    def fitted(part):
        rows = [r for rows, _, _ in part for r in rows]
        tps = [t for _, tps, _ in part for t in tps]
        w, b = C.fit(rows, tps, names)
        return lambda r: b + sum(wi * r[n] for wi, n in zip(w, names))

    halves = (images[0::2], images[1::2])
    check = []
    for a, b in ((0, 1), (1, 0)):
        check.append((_ap(halves[b], lambda r: r["raw"]), _ap(halves[b], fitted(halves[a]))))
    rows = [r for rows, _, _ in images for r in rows]
    tps = [t for _, tps, _ in images for t in tps]
    weights, bias = C.fit(rows, tps, names)
    split = os.path.relpath(os.path.abspath(args.data), ROOT)
    block = dict(candidate_min_score=C.CANDIDATE_MIN_SCORE, features=names, weights=weights, bias=bias,
                 fitted_on=f"{split}, {len(images)} images, {len(rows)} kept boxes, {sum(tps)} true positives at IoU 0.5"
                 f"{', NMS and voting with IoU*' if args.iou == 'approx' else ''}")
    key = CALIBRATION_KEY[args.iou]
    C.check(block, key)
    report = dict(key=key, block=block, ap50_raw_all=round(_ap(images, lambda r: r["raw"]), 4),
                  held_out=[dict(raw=round(r, 4), calibrated=round(c, 4)) for r, c in check])
    print(json.dumps(report))
    if args.dry_run:
        return 0
    out = dict(anchors, **{key: block})
    tmp = args.anchors + ".tmp"
    with open(tmp, "w") as f:
        json.dump(out, f, indent=1)
    os.replace(tmp, args.anchors)
    print(f"calibrate: wrote {key} into {args.anchors}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
