"""Evaluate models/rotation_squeezedet.onnx on the held-out test split (seeds never used in training).

Runs the exported ONNX file in onnxruntime (the artifact the Rust side loads), decodes it with the
contract's reference decode + NMS (aerograsp_train.decode), and reports:
- AP at IoU 0.5 (and 0.25) with exact polygon IoU, VOC all-point interpolation (not 11-point);
  a detection is a TP when IoU >= thr with a still-unmatched GT, greedy by score per image;
  bottles less than half visible (data.VISIBLE_MIN) are VOC's "difficult": not counted, and a
  detection on one is neither TP nor FP (`ap50_incl_hidden` counts them as misses, as before);
- theta error (median, p95, degrees) of TPs at IoU 0.5 whose GT has a defined angle, over all TPs the
  AP counts and over those at the operating score (what the daemon acts on);
- AP@0.5 by the GT's long side (< 40, 40-80, >= 80 px) with COCO's ignore rule for the others;
- where it fails: recall at IoU 0.5 by bottle look, shape, tilt, box length and camera height, and
  false positives per image at the operating threshold (`breakdown`);
- optionally (--bench) onnxruntime latency, median and p99, at 1 and 2 threads;
- optionally (--records R.npz) the per-image records, for a paired comparison of two models (compare.py).

With `--detector target/release/aerograsp` the detections come from the Rust binary instead
(`aerograsp detect --json`: tract, its decoder, NMS with `--detector-iou exact` or the paper's `approx`
IoU*, voting and calibration), scored the same way: the AP of what the drone runs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def pr_curve(scores, tps, n_gt: int):
    """Detections by score, best first (stable) -> (scores, precision, recall) after each one."""
    import numpy as np

    order = np.argsort(-np.asarray(scores), kind="stable")
    tp = np.asarray(tps, dtype=np.float64)[order]
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    return np.asarray(scores, dtype=np.float64)[order], ctp / np.maximum(ctp + cfp, 1e-9), ctp / n_gt


def voc_ap(scores, tps, n_gt: int) -> float:
    import numpy as np

    if n_gt == 0 or len(scores) == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="stable")
    return weighted_voc_ap(np.asarray(tps)[order], np.ones(len(order)), n_gt)


def best_f1(scores, tps, n_gt: int) -> dict:
    """The score threshold with the best F1 on the PR curve (where to set the daemon's score_threshold)."""
    import numpy as np

    if n_gt == 0 or len(scores) == 0:
        return dict(threshold=None, f1=0.0, precision=0.0, recall=0.0)
    sc, prec, rec = pr_curve(scores, tps, n_gt)
    f1 = 2 * prec * rec / np.maximum(prec + rec, 1e-9)
    # a threshold keeps every detection scoring at least it, so only the last of equal scores counts
    last = np.r_[sc[1:] != sc[:-1], True]
    i = int(np.argmax(np.where(last, f1, -1)))
    return dict(threshold=round(float(sc[i]), 3), f1=round(float(f1[i]), 4), precision=round(float(prec[i]), 4),
                recall=round(float(rec[i]), 4))


def _bucket(v: float, edges) -> str:
    for lo, hi in zip(edges[:-1], edges[1:]):
        if lo <= v < hi:
            return f"{lo:g}+" if hi >= 1e8 else f"{lo:g}-{hi:g}"
    return f">={edges[-1]:g}" if v >= edges[-1] else f"<{edges[0]:g}"


def gt_attributes(box, bottle: dict | None, camera: dict | None) -> dict:
    """The attributes a miss is counted under: the label's look/shape metadata and the box geometry."""
    attrs = {"long_side_px": _bucket(max(box[2], box[3]), [0, 40, 80, 160, 1e9])}
    if bottle:
        attrs["look"] = bottle.get("look", "?")
        attrs["kind"] = bottle.get("shape", {}).get("kind", "?")
        attrs["tilt_deg"] = _bucket(float(bottle.get("tilt_deg", 0.0)), [0, 30, 60, 120, 150, 181])
        attrs["on_cube"] = str(bool(bottle.get("on_cube", False))).lower()
    if camera:
        attrs["cam_height_m"] = _bucket(float(camera.get("height_m", 0.0)), [0, 0.75, 1.5, 3.01])
    return attrs


SIZE_RANGES = {"long_side_lt_40px": (0.0, 40.0), "long_side_40_80px": (40.0, 80.0), "long_side_ge_80px": (80.0, 1e9)}


def match_detections(iou, thr: float, det_long=None, gt_long=None, lo: float = 0.0, hi: float = float("inf"),
                     difficult=None):
    """Greedy matching of one image's detections (best first) to its GTs: each takes the unused GT of
    highest IoU >= thr (the first of equal ones). With a size range [lo, hi) of the long side, COCO's
    area-range rule: GTs outside are ignored (matched only when no GT in range is), a detection
    matching an ignored GT is dropped, and so is an unmatched detection whose own size is outside.
    GTs flagged `difficult` (mostly hidden, data.VISIBLE_MIN) are ignored the same way, as VOC does.

    iou (D, G) -> (per detection: the GT index, -1 for a false positive, None when dropped;
    number of GTs in range and not difficult).
    """
    n_d = len(iou)
    n_g = len(iou[0]) if n_d else (len(gt_long) if gt_long is not None else len(difficult) if difficult is not None else 0)
    ignored = [(gt_long is not None and not (lo <= gt_long[g] < hi)) or (difficult is not None and bool(difficult[g]))
               for g in range(n_g)]
    used = [False] * n_g
    out = []
    for d in range(n_d):
        pick = -1
        for want_ignored in (False, True):  # a GT in range first, as COCO
            best = thr
            for g in range(n_g):
                if not used[g] and ignored[g] == want_ignored and iou[d][g] >= thr and (pick < 0 or iou[d][g] > best):
                    best, pick = iou[d][g], g
            if pick >= 0:
                break
        if pick >= 0:
            used[pick] = True
            out.append(None if ignored[pick] else pick)
        else:
            out.append(-1 if det_long is None or lo <= det_long[d] < hi else None)
    return out, sum(1 for x in ignored if not x)


def match_in_range(iou, scores, det_long, gt_long, lo: float, hi: float, thr: float = 0.5, difficult=None):
    """(score, is TP) of the detections `match_detections` keeps for the size range, and its GT count."""
    matched, n_in = match_detections(iou, thr, det_long, gt_long, lo, hi, difficult)
    return [(float(scores[d]), m >= 0) for d, m in enumerate(matched) if m is not None], n_in


def _bucket_order(item):
    """Numeric buckets ("40-80", "160+") by their lower bound, names alphabetically after them."""
    head = item[0].split("-")[0].rstrip("+")
    try:
        return (0, float(head), "")
    except ValueError:
        return (1, 0.0, item[0])


FP_KINDS = ("background", "duplicate", "off_target")


def fp_kinds(iou, matched, scores, threshold: float, touch: float = 0.1) -> dict:
    """One image's false positives at score >= threshold, by what they sit on:
    "duplicate": a second box on a bottle another detection found; "off_target": on a bottle nobody found
    but with IoU < the match threshold (the box is off); "background": IoU <= touch with every bottle
    (a distractor, a texture). Decides whether misses or look-alikes cost the AP.
    """
    found = {j for j in matched if j is not None and j >= 0}
    out = dict.fromkeys(FP_KINDS, 0)
    for d, j in enumerate(matched):
        if j != -1 or scores[d] < threshold:
            continue
        row = list(iou[d]) if len(iou) else []
        if not row or max(row) <= touch:
            out["background"] += 1
        else:
            out["duplicate" if int(max(range(len(row)), key=row.__getitem__)) in found else "off_target"] += 1
    return out


def breakdown(gt_records, fp_scores_per_image, threshold: float) -> dict:
    """gt_records: (attrs dict, hit bool) per GT; fp_scores_per_image: list of FP score lists.

    -> {"recall_by": {attr: {value: [hits, n]}}, "fp_per_image_at": threshold, "fp_per_image": x,
        "images_with_fp": n}
    """
    by: dict = {}
    for attrs, hit in gt_records:
        for k, v in attrs.items():
            h_n = by.setdefault(k, {}).setdefault(v, [0, 0])
            h_n[0] += int(bool(hit))
            h_n[1] += 1
    fps = [sum(1 for s in scores if s >= threshold) for scores in fp_scores_per_image]
    return dict(recall_by={k: dict(sorted(v.items(), key=_bucket_order)) for k, v in sorted(by.items())},
                fp_per_image_at=threshold,
                fp_per_image=round(sum(fps) / max(len(fps), 1), 3), images_with_fp=sum(1 for n in fps if n))


def weighted_voc_ap(tps_by_score, weights, n_gt: float) -> float:
    """VOC all-point AP of detections already sorted best first (stable), each counted `weights` times: equal to
    the AP of the repeated detections (copies share a score, so they sit together in the stable order, and the
    precision envelope skips their inner points), without building them. voc_ap is the case of weights 1."""
    import numpy as np

    if n_gt <= 0 or len(tps_by_score) == 0:
        return 0.0
    tp = np.asarray(tps_by_score, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    ctp, cfp = np.cumsum(w * tp), np.cumsum(w * (1 - tp))
    prec, rec = ctp / np.maximum(ctp + cfp, 1e-9), ctp / n_gt
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.maximum.accumulate(np.concatenate([[0.0], prec, [0.0]])[::-1])[::-1]
    i = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


def _prepare(det_image, det_scores, det_tps, gts_per_image, theta_image, theta_deg) -> dict:
    """One evaluation's records as the arrays a resample weighs: detections best first (stable), each with its
    image index into gts_per_image, and each theta error with its image index."""
    import numpy as np

    order = np.argsort(-np.asarray(det_scores, dtype=np.float64), kind="stable")
    return dict(d_img=np.asarray(det_image, dtype=np.int64)[order], d_tp=np.asarray(det_tps, dtype=np.float64)[order],
                gts=np.asarray(gts_per_image, dtype=np.float64), t_img=np.asarray(theta_image, dtype=np.int64),
                t_err=np.asarray(theta_deg, dtype=np.float64))


def _figures(p: dict, counts):
    """AP@0.5 and the theta median / p95 of one draw: image k counted counts[k] times (None: no angle error drawn)."""
    import numpy as np

    ap = weighted_voc_ap(p["d_tp"], counts[p["d_img"]], float(counts @ p["gts"]))
    e = np.repeat(p["t_err"], counts[p["t_img"]])  # empty when no drawn image has an angle error
    if not len(e):
        return ap, None, None
    return ap, float(np.median(e)), float(np.percentile(e, 95))


def interval(v, level: float = 0.95):
    """Percentile interval and standard error of a figure over the draws (None: no draws)."""
    import numpy as np

    if not v:
        return None
    v = np.asarray(v)
    lo, hi = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    return dict(lo=round(float(np.percentile(v, lo)), 4), hi=round(float(np.percentile(v, hi)), 4),
                se=round(float(np.std(v, ddof=1)), 4) if len(v) > 1 else None)


def bootstrap(det_image, det_scores, det_tps, gts_per_image, theta_image, theta_deg, resamples: int = 1000,
              seed: int = 0, level: float = 0.95) -> dict:
    """How far AP@0.5 and the theta median / p95 could move on another draw of as many images: the images are
    resampled with replacement (a detection and a theta error go with their image), and the percentile
    interval and standard error of each figure over `resamples` draws are returned.
    det_image / theta_image hold each detection's / error's image index into gts_per_image."""
    import numpy as np

    n_img = len(gts_per_image)
    if n_img == 0 or resamples <= 0:
        return {}
    p = _prepare(det_image, det_scores, det_tps, gts_per_image, theta_image, theta_deg)
    rng = np.random.default_rng(seed)
    ap, med, p95 = [], [], []
    for _ in range(resamples):
        a, m, q = _figures(p, np.bincount(rng.integers(0, n_img, n_img), minlength=n_img))
        ap.append(a)
        if m is not None:
            med.append(m)
            p95.append(q)
    return dict(resamples=resamples, level=level, seed=seed, unit="image", ap50_all_point=interval(ap, level),
                theta_err_deg_median=interval(med, level), theta_err_deg_p95=interval(p95, level))


RECORD_KEYS = ("images", "det_image", "det_score", "det_tp", "gts_per_image", "theta_image", "theta_deg")


def save_records(path, images, det_image, det_scores, det_tps, gts_per_image, theta_image, theta_deg):
    """What a paired comparison of two models needs from one evaluation (compare.py): the images by their path
    under the split, and the bootstrap's records."""
    import numpy as np

    np.savez_compressed(path, images=np.asarray(images, dtype=str), det_image=np.asarray(det_image, dtype=np.int64),
                        det_score=np.asarray(det_scores, dtype=np.float64), det_tp=np.asarray(det_tps, dtype=bool),
                        gts_per_image=np.asarray(gts_per_image, dtype=np.int64),
                        theta_image=np.asarray(theta_image, dtype=np.int64),
                        theta_deg=np.asarray(theta_deg, dtype=np.float64))


def theta_by(errors_deg, values, edges) -> dict:
    """theta error median / p95 / n grouped by a GT attribute into [edges[i], edges[i+1]) buckets."""
    import numpy as np

    groups: dict = {}
    for e, a in zip(errors_deg, values):
        groups.setdefault(_bucket(a, list(edges)), []).append(e)
    return {k: dict(median=round(float(np.median(v)), 2), p95=round(float(np.percentile(v, 95)), 2), n=len(v))
            for k, v in sorted(groups.items(), key=_bucket_order)}


def theta_by_aspect(errors_deg, aspects, edges=(1.0, 1.5, 2.0, 3.0, 1e9)) -> dict:
    """By the GT's w/h: a near-round box has a weakly defined angle."""
    return theta_by(errors_deg, aspects, edges)


def theta_by_score(errors_deg, scores, operating_score: float) -> dict:
    """theta error below and at/above the operating score: the second is what the daemon acts on."""
    return theta_by(errors_deg, scores, (0.0, operating_score, 1e9))


def theta_by_size(errors_deg, long_sides_px, edges=(0.0, 40.0, 80.0, 1e9)) -> dict:
    """By the GT's long side in px, the ranges of ap50_by_size: at stride 16 a 30 px bottle spans two cells."""
    return theta_by(errors_deg, long_sides_px, edges)


DETECTOR_CHUNK = 100  # images per `aerograsp detect` call: one model load each, short argument lists


def detector_boxes(doc: dict, paths: list[str]) -> dict:
    """`aerograsp detect --json`'s document -> {image path: (boxes (N,5) cx,cy,w,h,theta_rad; scores (N,))}.
    Raises ValueError naming the image when the binary reports an error for it or leaves it out."""
    import numpy as np

    out = {}
    for im in doc.get("images", []):
        if im.get("error"):
            raise ValueError(f"{im.get('image')}: {im['error']}")
        dets = im.get("detections") or []
        boxes = np.array([[d["cx"], d["cy"], d["w"], d["h"], d["theta_rad"]] for d in dets], dtype=np.float64).reshape(-1, 5)
        out[im["image"]] = (boxes, np.array([d["score"] for d in dets], dtype=np.float64))
    missing = [p for p in paths if p not in out]
    if missing:
        raise ValueError(f"{missing[0]}: not in the detector's output ({len(missing)} image(s) missing)")
    return out


def run_detector(binary: str, paths: list[str], onnx: str, anchors: str, min_score: float, iou: str) -> dict:
    """Detections of the Rust binary on `paths`, DETECTOR_CHUNK images per call."""
    import subprocess

    out = {}
    for i in range(0, len(paths), DETECTOR_CHUNK):
        chunk = paths[i:i + DETECTOR_CHUNK]
        cmd = [binary, "detect", "--json", "--threshold", str(min_score), "--iou", iou, "--model", onnx,
               "--anchors", anchors, *chunk]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=120 + 2 * len(chunk))
        except subprocess.TimeoutExpired as e:
            raise ValueError(f"{binary} detect: no answer within {e.timeout:.0f} s on {chunk[0]}..") from e
        # exit 1 with a report: some image failed, and detector_boxes names it (sitl/eval_camera_detection.py alike)
        if r.returncode not in (0, 1) or not r.stdout.strip():
            raise ValueError(f"{binary} detect exited {r.returncode} on {chunk[0]}..: {r.stderr.strip()[-400:]}")
        try:
            doc = json.loads(r.stdout)
        except json.JSONDecodeError as e:
            raise ValueError(f"{binary} detect --json: unreadable output on {chunk[0]}.. ({e})") from e
        out.update(detector_boxes(doc, chunk))
    return out


def emit(doc: dict, out_path: str | None) -> None:
    """The result as one JSON line on stdout, and indented into out_path when given."""
    print(json.dumps(doc))
    if out_path:
        with open(out_path, "w") as f:
            json.dump(doc, f, indent=1)


def main(argv=None) -> int:
    import numpy as np
    import onnxruntime as ort

    from aerograsp_train import decode as D
    from aerograsp_train.data import VISIBLE_MIN, ShardIndex, load_image
    from aerograsp_train.geometry import angle_error, canonical, rotated_iou

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--onnx", default=os.path.join(ROOT, "models", "rotation_squeezedet.onnx"))
    ap.add_argument("--anchors", default=os.path.join(ROOT, "models", "anchors.json"))
    ap.add_argument("--data", default=os.path.join(HERE, "data", "test"))
    ap.add_argument("--max-images", type=int, default=500)
    ap.add_argument("--min-score", type=float, default=0.05)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--nms-iou", type=float, default=None, help="NMS IoU threshold (default: decode.NMS_IOU)")
    ap.add_argument("--no-vote", action="store_true", help="NMS output as is, without box voting")
    ap.add_argument("--operating-score", type=float, default=0.4,
                    help="the daemon's score_threshold: misses and false positives are counted there")
    ap.add_argument("--bench", action="store_true", help="also time onnxruntime at 1 and 2 threads")
    ap.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                    help="resample the images N times for intervals on AP@0.5 and theta (0: none)")
    ap.add_argument("--out", help="write the JSON result here too")
    ap.add_argument("--records", metavar="R.npz",
                    help="save the per-image records (detections, GT counts, theta errors) for compare.py")
    ap.add_argument("--detector", metavar="BIN", help="score the Rust binary's detections (BIN detect --json), not onnxruntime's")
    ap.add_argument("--detector-iou", choices=["exact", "approx"], default="exact", help="the binary's NMS overlap (--iou)")
    args = ap.parse_args(argv)
    if args.bootstrap < 0:
        print(f"evaluate: --bootstrap {args.bootstrap}: the number of resamples cannot be negative", file=sys.stderr)
        return 2
    if args.records and not args.records.endswith(".npz"):  # numpy would add the suffix behind the user's back
        print(f"evaluate: --records {args.records}: the file name must end in .npz", file=sys.stderr)
        return 2
    for flag, path in (("--records", args.records), ("--out", args.out)):
        if path and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            print(f"evaluate: {flag} {path}: no such directory (checked before evaluating, so no run is lost)",
                  file=sys.stderr)
            return 2
    if args.detector and (args.nms_iou is not None or args.no_vote):
        print("evaluate: --nms-iou and --no-vote apply to the Python decode, not to --detector", file=sys.stderr)
        return 2

    anchors = D.load_anchors(args.anchors)
    nms_iou = D.NMS_IOU if args.nms_iou is None else args.nms_iou
    so = ort.SessionOptions()
    so.intra_op_num_threads = args.threads
    so.inter_op_num_threads = 1
    sess = None if args.detector else ort.InferenceSession(args.onnx, so, providers=["CPUExecutionProvider"])
    index = ShardIndex(args.data)
    items = index.items[: args.max_images]
    if not items:
        print(f"evaluate: no test images under {args.data}", file=sys.stderr)
        return 1
    rust = None
    if args.detector:
        try:
            rust = run_detector(args.detector, [it["path"] for it in items], args.onnx, args.anchors, args.min_score,
                                args.detector_iou)
        except (OSError, ValueError) as e:
            print(f"evaluate: --detector: {e}", file=sys.stderr)
            return 1
    res = {0.5: ([], []), 0.25: ([], [])}
    res_incl_hidden = ([], [])  # AP@0.5 the way it was counted before labels recorded visibility
    n_gt_all = 0
    th_err, th_aspect, th_size, th_score = [], [], [], []
    th_image, det_image, gts_per_image = [], [], []  # for the bootstrap: which image each record came from
    n_valid_gt = 0
    gt_records, fp_scores = [], []
    fp_kind_counts = dict.fromkeys(FP_KINDS, 0)
    by_size = {k: ([], [], [0]) for k in SIZE_RANGES}
    for i_img, it in enumerate(items):
        if rust is not None:
            boxes, scores = rust[it["path"]]
        else:
            x = load_image(it["path"])[None]
            outs = sess.run(None, {"image": x})  # preds, and preds_fine where the model has the fine level
            preds = outs if len(outs) > 1 else outs[0]
            boxes, scores = D.detect(preds, anchors, min_score=args.min_score, nms_iou=nms_iou, vote=not args.no_vote)
        gts, hard = it["boxes"], it["difficult"]
        gts_per_image.append(int((~hard).sum()))
        n_gt_all += len(gts)
        n_valid_gt += int((it["valid"] & ~hard).sum())
        iou = np.array([[rotated_iou(b, g) for g in gts] for b in boxes]).reshape(len(boxes), len(gts))
        for di, bj in enumerate(match_detections(iou, 0.5)[0]):
            res_incl_hidden[0].append(float(scores[di]))
            res_incl_hidden[1].append(bj >= 0)
        hit_op = np.zeros(len(gts), dtype=bool)
        for thr, (sc, tp) in res.items():
            matched, _ = match_detections(iou, thr, difficult=hard)
            fp_here = []
            for di, bj in enumerate(matched):
                if bj is None:  # on a mostly hidden bottle: neither right nor wrong
                    continue
                sc.append(float(scores[di]))
                tp.append(bj >= 0)
                if thr == 0.5:
                    det_image.append(i_img)
                if bj < 0:
                    fp_here.append(float(scores[di]))
                    continue
                if thr == 0.5:
                    hit_op[bj] |= bool(scores[di] >= args.operating_score)
                    if it["valid"][bj]:
                        b = canonical(*boxes[di])
                        th_err.append(float(np.degrees(angle_error(b[4], gts[bj][4]))))
                        th_aspect.append(float(gts[bj][2] / max(gts[bj][3], 1e-9)))
                        th_size.append(float(max(gts[bj][2], gts[bj][3])))
                        th_score.append(float(scores[di]))
                        th_image.append(i_img)
            if thr == 0.5:
                fp_scores.append(fp_here)
                for k, v in fp_kinds(iou, matched, scores, args.operating_score).items():
                    fp_kind_counts[k] += v
        for k, (lo, hi) in SIZE_RANGES.items():
            pairs, n_in = match_in_range(iou, scores, np.maximum(boxes[:, 2], boxes[:, 3]) if len(boxes) else [],
                                         np.maximum(gts[:, 2], gts[:, 3]) if len(gts) else [], lo, hi,
                                         difficult=hard)
            by_size[k][0].extend(p[0] for p in pairs)
            by_size[k][1].extend(p[1] for p in pairs)
            by_size[k][2][0] += n_in
        bottles = it.get("bottles") or [None] * len(gts)
        for gj in np.nonzero(~hard)[0]:
            gt_records.append((gt_attributes(gts[gj], bottles[gj], it.get("camera")), hit_op[gj]))
    n_gt = sum(gts_per_image)
    out = dict(
        onnx=os.path.relpath(args.onnx, ROOT), test_images=len(items), test_boxes=n_gt,
        difficult_boxes=n_gt_all - n_gt, visible_min=VISIBLE_MIN,
        ap50_all_point=round(voc_ap(*res[0.5], n_gt), 4), ap25_all_point=round(voc_ap(*res[0.25], n_gt), 4),
        ap50_incl_hidden=round(voc_ap(*res_incl_hidden, n_gt_all), 4),
        theta_err_deg_median=round(float(np.median(th_err)), 2) if th_err else None,
        theta_err_deg_p95=round(float(np.percentile(th_err, 95)), 2) if th_err else None,
        theta_err_n=len(th_err), angle_defined_gts=n_valid_gt, min_score=args.min_score,
        iou="exact polygon",
        nms=(dict(detector=os.path.basename(args.detector), iou=args.detector_iou) if args.detector
             else dict(top_n=D.TOP_N, iou=nms_iou, vote=not args.no_vote)),
        score_calibration=(D.calibration_for(anchors, args.detector_iou if args.detector else "exact") or {}).get("fitted_on"),
        operating_score=args.operating_score,
        breakdown=dict(breakdown(gt_records, fp_scores, args.operating_score), fp_kinds=fp_kind_counts),
        theta_by_aspect=theta_by_aspect(th_err, th_aspect),
        theta_by_size_px=theta_by_size(th_err, th_size),
        theta_by_score=theta_by_score(th_err, th_score, args.operating_score),
        best_f1_at_iou50=best_f1(*res[0.5], n_gt),
        ap50_by_size={k: dict(ap=round(voc_ap(sc, tp, n[0]), 4), gts=n[0]) for k, (sc, tp, n) in by_size.items()},
        bootstrap=bootstrap(det_image, *res[0.5], gts_per_image, th_image, th_err, resamples=args.bootstrap),
    )
    if args.bench:
        x = np.zeros((1, 3, 240, 424), dtype=np.float32)
        for t in (1, 2):
            so = ort.SessionOptions()
            so.intra_op_num_threads = t
            s = ort.InferenceSession(args.onnx, so, providers=["CPUExecutionProvider"])
            for _ in range(5):
                s.run(None, {"image": x})
            ts = []
            for _ in range(50):
                t0 = time.perf_counter()
                s.run(None, {"image": x})
                ts.append((time.perf_counter() - t0) * 1000)
            out[f"ort_{t}thread_ms"] = dict(median=round(float(np.median(ts)), 2), p99=round(float(np.percentile(ts, 99)), 2))
    if args.records:
        save_records(args.records, [os.path.relpath(it["path"], args.data) for it in items], det_image, *res[0.5],
                     gts_per_image, th_image, th_err)
    emit(out, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
