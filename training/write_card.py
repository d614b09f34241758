"""Write models/MODEL_CARD.md from the checkpoint that was exported and an evaluate.py result."""

from __future__ import annotations

import argparse
import glob
import json
import os
import re
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

TEMPLATE = """# Rotation-SqueezeDet (aerograsp) — model card

**Status: {status}.** Trained {step} steps (batch 20) on synthetic data only; run `{run}`.

## Files
- `models/rotation_squeezedet.onnx` ({size_mb} MB, opset 13): input `image` float32 1x3x240x424 (RGB,
  `(pixel/255 - mean)/std`, mean (0.485, 0.456, 0.406), std (0.229, 0.224, 0.225)); output `preds`
  float32 1x486x14x26, channel `k*6 + f`, f = (v_x, v_y, v_w, v_h, v_theta, conf_logit) — exactly
  docs/CONTRACTS.md "Detector model".{fine_output} `models/anchors.json`: the 9 k-means sizes x 9 angles, grid, mean/std.
- Reference decode + NMS: `training/aerograsp_train/decode.py` (numpy). Post-processing used for the
  figures below: top 64 scores, score >= {min_score}, greedy NMS at exact polygon IoU 0.4{voting}{calibration}.

## Model
- Backbone: torchvision `squeezenet1_1(weights=None).features`, from scratch (no ImageNet weights), BatchNorm
  after every conv in training, folded into the convs at export; ceil-mode max-pools trained as a right/bottom
  zero pad + floor pool and exported as two separable pools, 3x1 stride (2,1) then 1x3 stride (1,2), padded
  right/bottom (bit-identical after ReLU; tract runs it in half the time, see training/export.py).
- Head: 3x3 depthwise conv (+BN, ReLU) + 1x1 conv 512 -> 486 (K = 81 R-anchors = 9 sizes x 9 angles
  {{0, pi/9, ..., 8pi/9}}, 6 values each, no class score). About 0.09 GMAC instead of the 0.95 GMAC of a
  3x3x567 ConvDet (63 % of the whole reference model), keeping a 3x3 receptive field for the head.{head_extra}
- Encoding as the paper: v_x = (cx - cx_a)/w_a, v_y = (cy - cy_a)/h_a, v_w = log(w/w_a), v_h = log(h/h_a),
  v_theta = theta - theta_a wrapped into (-pi/2, pi/2]. Long side is w; theta in [0, pi) from image +x towards +y.
- The network regresses from its true receptive-field centres (16*j + 15.5, 16*i + 15.5); the export adds a
  constant to v_x, v_y so the file decodes against the contract's centres ((j+0.5)*424/26, (i+0.5)*240/14)
  exactly (checked at export: max difference {dec_err} px).
- Anchor sizes (w, h px): {sizes}.

## Training
- Loss: SqueezeDet (KITTI coefficients): 5 x squared deltas over positives / N_obj with the angle residual
  wrapped (periodic, period pi) and masked for angle-free boxes; confidence (sigmoid - IoU(pred, GT))^2
  x 75 / N_obj on positives, sigmoid^2 x 100 / (N_anchor - N_obj) on negatives; no class term.{conf_note}
  Plus (ours) a hard-negative term: its weight x the mean sigmoid^2 of each image's 3 x n_pos (at least 8)
  highest-scoring background anchors, i.e. neither positive nor within IoU 0.3 of a GT (SSD's 3:1 mining;
  aerograsp_train/loss.py). Weight by segment: {hard_segments}.
- Matching: SqueezeDet's one best unclaimed anchor per GT by exact polygon IoU (candidates pre-ranked by the
  paper's IoU*, wrapped, top 160 computed exactly), nearest-anchor fallback; plus (ours) anchors with IoU >= 0.5
  (at most 6 per GT) as positives.{match_note}
{recovered_line}- Schedule: SGD momentum 0.9, weight decay 1e-4, linear warm-up over the first 300 steps, per-tensor gradient
  clip by segment: {clip_segments} (SqueezeDet's 1.0; 0 = off), batch 20; base lr by segment (from the run's log: each start/resume and its arguments):
  {lr_segments} (train.py also halves it every 10k steps). 3 of 4 steps use 160x288 crops aligned to the stride (boxes whole
  inside), every 4th a full 240x424 frame; horizontal flips.
- Steps: **{step}** ({ema} smoothed loss at the end). CPU only ({threads} torch threads), at nice 19 on a shared 2-core machine.{averaged}
  Precision by segment: {precision_segments} (bf16: torch autocast on AVX-512 BF16 with fp32 master weights,
  BN statistics and loss, channels-last; 2.9x faster a step here).

## Data (synthetic only)
- Rendered with MuJoCo (`training/gen_data.py`, seeds recorded per image): {n_train} training images in
  {n_shards} shards at the time of this export ({ck_images} were indexed by the run when the checkpoint was
  saved), 424x240, D435-like pinhole (fx = fy = 308 px). Bottles (4 shape families; clear, tinted, glass,
  opaque; label bands; alpha 0.25-1), tilt 0-180 deg (lying, upright, upside down, any), on the floor or on a
  cube; 0, 1 or 2 bottles a frame (10 % none); procedural floor/wall/sky textures; random sun/fill/head
  lights and shadows; camera height 0.35-3 m, pitch down 20-90 deg, roll +-12 deg; up to 10 distractors
  (cans, boxes, sticks, leaves, stones); exposure, gamma, white balance, Gaussian and motion blur, noise, JPEG.
{sitl_line}{growth_line}- Labels: the bottle's 3D geometry projected; the box is aligned with the projected bottle axis; boxes with
  w/h < 1.2 (upright bottles seen from above) have their angle masked ({n_masked} of {n_all_boxes} test boxes).
{hidden_line}- Test split: {n_test} images, shard seeds 900000+ (training shards use 1000+; never shared).

## Results (test split, `training/evaluate.py`)
| metric | value |
|---|---|
| AP@0.5, exact polygon IoU, VOC all-point | {ap50}{ap50_interval} |
| AP@0.25, same | {ap25} |
{incl_hidden_row}| theta error median / p95 (TPs at IoU 0.5, angle defined) | {th_med} / {th_p95} deg (n = {th_n}){theta_interval} |
{size_rows}
| onnxruntime latency 1 / 2 threads, median (p99) | {lat1} / {lat2} ms |

{notes}
{latency}

{failures}
{sitl_eval}
## Limits
- Synthetic data only: never seen a real photograph, a real D435 image, UAV-BD, motion blur from the drone,
  the arm reaching into view (only the stowed gripper, in the SITL shards), crushed/deformed bottles, real
  grass or clutter over a bottle, water, people; its distractors (sticks, cans) are still often scored as
  bottles.
- The SITL-frame figures are in-domain: the SITL shards and the evaluation grid are different draws of the
  same simulated scene with its one bottle, so they say the pipeline works on the simulator's camera, not
  that the detector generalizes.
- Bottles are always fully inside the frame in training (no truncated bottles); behaviour on bottles cut by
  the image border is unknown. Bottles smaller than about 10 px are rare in the data.
{calibration_limit}- {step} steps is far from converged (SqueezeDet trains for tens of thousands): treat detections as a smoke
  test of the pipeline, not as a perception system. Training continues from `training/runs/{run}/last.pt`
  (see training/README.md).
"""


def run_segments(log_path: str, last_step: int) -> list[dict]:
    """The run's (re)starts from its log's `# ... start|resume at step N, ... args {...}` lines.

    A segment is a stretch with the same base lr, threads, hard-negative weight, gradient clip, precision,
    confidence target and --head argument (logs older than the bf16 change carry no precision token: fp32;
    older than --clip-norm: clip 1; older than --conf-target: iou; --head None means the checkpoint's).
    """
    import ast

    segs = []
    for line in open(log_path):
        m = re.match(r"# \S+ \S+ (?:start|resume) at step (\d+), (.*?)args (\{.*\})\s*$", line)
        if m:
            a = ast.literal_eval(m.group(3))
            prec = "bf16" if re.search(r"\bbf16\b", m.group(2)) else "fp32"
            segs.append(dict(step=int(m.group(1)), lr=a["lr"], threads=a.get("threads", 1),
                             hard_neg=a.get("hard_neg", 0.0), clip=a.get("clip_norm", 1.0), precision=prec,
                             conf_target=a.get("conf_target", "iou"), head=a.get("head"),
                             branch_lr_mult=a.get("branch_lr_mult", 10.0), min_pos=a.get("min_pos", 1),
                             # --min-pos and the loss's hidden-bottle ignore came in one change, so a start
                             # line with min_pos in its args trained with it (the "hidden boxes" count
                             # came later)
                             hidden_ignored="min_pos" in a or "hidden boxes ignored" in m.group(2)))
    key = lambda sg: tuple(sg[k] for k in ("lr", "threads", "hard_neg", "clip", "precision", "conf_target", "head",  # noqa: E731
                                           "branch_lr_mult", "min_pos", "hidden_ignored"))
    merged = []
    for sg in segs:
        if sg["step"] <= last_step and (not merged or key(merged[-1]) != key(sg)):
            merged.append(sg)
    return merged


def _spans(segs: list[dict], last_step: int, field: str) -> list[list]:
    """[value, from, to] for each run of equal `field` over the segments."""
    out, ends = [], [sg["step"] for sg in segs[1:]] + [last_step]
    for sg, end in zip(segs, ends):
        if not out or out[-1][0] != sg[field]:
            out.append([sg[field], sg["step"], end])
        else:
            out[-1][2] = end
    return out


def size_rows(by_size: dict | None) -> str:
    """Table rows for AP@0.5 by the GT's long side (evaluate.py, COCO's ignore rule for the other sizes)."""
    names = {"long_side_lt_40px": "< 40 px", "long_side_40_80px": "40-80 px", "long_side_ge_80px": ">= 80 px"}
    return "\n".join(f"| AP@0.5, bottles with a long side {names.get(k, k)} ({v['gts']} GTs; others ignored as COCO does) "
                     f"| {v['ap']} |" for k, v in (by_size or {}).items())


def intervals(boot: dict | None, *keys: str, digits: int = 3) -> str:
    """' (95 % interval lo-hi over N resamples of the test images)', one range per key joined by ' / ', rounded to
    `digits`, from evaluate.py's bootstrap over images; '' for an evaluation without one."""
    vs = [(boot or {}).get(k) for k in keys]
    if not all(vs):
        return ""
    ranges = " / ".join(f"{v['lo']:.{digits}f}-{v['hi']:.{digits}f}" for v in vs)
    return f" ({round(100 * boot['level'])} % interval {ranges} over {boot['resamples']} resamples of the test images)"


def _theta_line(by: str, groups: dict | None) -> str:
    """One card line of evaluate.py's theta_by_* groups, or nothing without them."""
    if not groups:
        return ""
    return (f"\ntheta error by {by} (median / p95 deg, n): "
            + "; ".join(f"{k}: {v['median']} / {v['p95']} ({v['n']})" for k, v in groups.items()) + "\n")


def failure_table(bd: dict, theta: dict | None = None, best: dict | None = None, theta_size: dict | None = None,
                  theta_score: dict | None = None) -> str:
    """Markdown for evaluate.py's breakdown: recall at the operating threshold by attribute."""
    if not bd:
        return ""
    names = {"long_side_px": "box long side (px)", "cam_height_m": "camera height (m)", "tilt_deg": "bottle tilt (deg)",
             "look": "look", "kind": "shape", "on_cube": "on the cube"}
    rows = []
    for attr in ["long_side_px", "cam_height_m", "tilt_deg", "look", "kind", "on_cube"]:
        vals = bd.get("recall_by", {}).get(attr)
        if vals:
            rows.append(f"| {names[attr]} | " + ", ".join(f"{v}: {h}/{n}" for v, (h, n) in vals.items()) + " |")
    return ("\n## Where it fails (test split)\n"
            f"Bottles found (IoU >= 0.5, score >= {bd['fp_per_image_at']}) out of those present, by attribute:\n\n"
            "| attribute | found / present |\n|---|---|\n" + "\n".join(rows) +
            f"\n\nFalse positives at score >= {bd['fp_per_image_at']}: {bd['fp_per_image']} an image "
            f"({bd['images_with_fp']} images with at least one)"
            + (f"; by what they sit on: {bd['fp_kinds']['background']} on background (IoU <= 0.1 with every bottle: "
               f"distractors, textures), {bd['fp_kinds']['duplicate']} duplicates of a found bottle, "
               f"{bd['fp_kinds']['off_target']} on a missed bottle with the box off" if bd.get("fp_kinds") else "")
            + ".\n"
            + _theta_line("the GT's aspect w/h", theta)
            + _theta_line("the GT's long side in px", theta_size)
            + _theta_line("the detection's score", theta_score)
            + (f"\nBest F1 at IoU 0.5 on the PR curve: {best['f1']} at score >= {best['threshold']} (precision "
               f"{best['precision']}, recall {best['recall']}).\n" if best and best.get("threshold") is not None else ""))


# model.FINE_LEVEL_HEADS, written out: the card (and its CI tests) run without torch, which model.py imports
FINE_LEVEL_HEADS = ("p8", "p8td", "p8td64")


def head_extra(head: str, grown: dict | None) -> str:
    """The card's sentence for a head beyond the linear one (model.py)."""
    grown_note = (f"; grown at step {grown['step']} beside the trained network, its last conv starting at zero and its "
                  f"learning rate {grown['branch_lr_mult']:g}x the base." if grown else ".")
    if head == "fine":
        return ("\n  Plus (ours) a passthrough of finer features, as YOLOv2's: fire5's stride-8 output through a 2x2 stride-2 "
                "conv to 64 channels (+BN, ReLU) and a 1x1 to 486, summed with the head (~35 M MACs, +5 %)" + grown_note)
    if head in FINE_LEVEL_HEADS:
        c = 64 if head == "p8td64" else 128
        td = (f" with FPN's top-down path (fire9's output through a 1x1 to {c}, upsampled 2x, zero-padded to the grid, "
              f"plus a 1x1 {c}-channel lateral of fire7's output)" if head != "p8" else " from fire7's output")
        return ("\n  Plus (ours) a second output `preds_fine` at stride 8 (29x52): the 4 smallest sizes x 9 angles again,"
                + td + ", a 3x3 depthwise conv (+BN, ReLU) and a 1x1 to 216 (docs/CONTRACTS.md, optional fine level)"
                + grown_note.replace("last conv starting at zero", "last conv starting near zero"))
    return ""


def low_rank_note(ranks: dict | None, log_path: str) -> str:
    """The card's sentence for output convs trained factorized (aerograsp_train/lowrank.py), if any."""
    if not ranks:
        return ""
    at = None
    if os.path.exists(log_path):
        for line in open(log_path):
            m = re.match(r"# step (\d+): factorized", line)
            at = int(m.group(1)) if m else at
    parts = ", ".join(f"`{name}` to rank {r}" for name, r in ranks.items())
    return (f"\n  The plain 1x1 output convs are factorized into two 1x1 convs each ({parts}): started "
            + (f"at step {at} " if at is not None else "")
            + "from the leading principal directions of their outputs on training images, then trained on.")


CALIBRATION_LIMIT = """- The score calibration was fitted on validation images of the same synthetic distribution: on real
  images neither its probabilities nor its gain in AP are known until it is refitted on labelled frames of
  the real camera (`training/calibrate.py --data DIR` takes any split in the shard format).
"""


def _calibration_report(path: str) -> tuple[dict, str]:
    """calibrate.py's printed json: its block, and its held-out checks as "raw -> calibrated, ..."."""
    with open(path) as f:
        c = json.load(f)
    return c["block"], ", ".join(f"{h['raw']} -> {h['calibrated']}" for h in c["held_out"])


def calibration_note(path: str | None) -> str:
    """The post-processing sentence's tail for a model whose anchors.json has a score calibration."""
    if not path:
        return ""
    b, checks = _calibration_report(path)
    return (f", then the score calibration in anchors.json (training/aerograsp_train/calibrate.py): each kept box's "
            f"score := a logistic fit of {', '.join(b['features'])}, on {b['fitted_on']}; candidates from raw score "
            f"{b['candidate_min_score']}, and the score thresholds here and in the daemon apply to the calibrated score. "
            f"Held out (fitted on half the validation images, scored on the other half, both ways): AP@0.5 {checks}")


def approx_calibration_note(path: str | None) -> str:
    """The tail for anchors.json's second fit, `score_calibration_approx` (calibrate.py --iou approx)."""
    if not path:
        return ""
    _, checks = _calibration_report(path)
    return (f"; for config `iou = \"approx\"` a second fit, `score_calibration_approx`, the same way with NMS and "
            f"voting at the paper's IoU* (held out, AP@0.5 with IoU* post-processing: {checks})")


def averaged_note(ck: dict) -> str:
    """The steps line's tail for a checkpoint that average.py made from several."""
    steps = ck.get("averaged_from")
    if not steps:
        return ""
    every = steps[1] - steps[0] if len(steps) > 1 else 0
    return (f"\n  The weights are the uniform average of the run's {len(steps)} checkpoints at steps {steps[0]}-{steps[-1]}"
            f" ({f'every {every}; ' if every else ''}`training/average.py`, SWA); BN statistics {ck.get('bn', '?')}.")


def recovered_line(log_path: str) -> str:
    """The card's bullet for a run rebuilt from an exported model (recover.py): whose steps came before, and
    where their schedule is written down. Empty for a run with its whole history in its log."""
    if not os.path.exists(log_path):
        return ""
    for line in open(log_path):
        m = re.match(r"# \S+ \S+ recovered at step (\d+) from (\S+)(?: of commit (\w+))? \(run (\S+)\)", line)
        if m:
            step, src, commit, run = m.groups()
            where = f"`git show {commit}:models/MODEL_CARD.md`" if commit else "that model's card"
            return (f"- Steps 0-{step} are run {run}'s. Its checkpoints were lost, so this run restarted from {src} "
                    f"(`training/recover.py`: BatchNorm unfolded with statistics from training images, momentum from zero); "
                    f"the schedule of those steps is in {where}. The segments below start at step {step}.\n")
    return ""


def grown_segment(segs: list[dict]) -> dict | None:
    """The first segment started with a head other than linear (where it was grown), if any."""
    return next((sg for sg in segs if sg["head"] not in (None, "linear")), None)


def match_note(segs: list[dict], last_step: int) -> str:
    """The card's sentences on --min-pos and on hidden bottles in the loss, where some segment differs from
    the defaults (min_pos 1; hidden bottles trained as any other before their labels recorded visibility)."""
    out = ""
    mp = _spans(segs, last_step, "min_pos")
    if any(v != 1 for v, _, _ in mp):
        out += (" At least N positives per GT (the next best overlapping anchors join), N by segment: "
                + "; ".join(f"{v} for steps {a}-{b}" for v, a, b in mp) + ".")
    hid = [(a, b) for v, a, b in _spans(segs, last_step, "hidden_ignored") if v]
    if hid:
        out += (" Bottles less than half visible (see Data) had no positive and no negative anchors for steps "
                + ", ".join(f"{a}-{b}" for a, b in hid) + "; before, they were trained as any other bottle.")
    return out


def hidden_line(ev: dict, n_all_boxes: int) -> tuple[str, str]:
    """(Labels bullet, results row) on the mostly hidden test bottles evaluate.py left out, or ("", "")
    for an evaluation of labels that did not record visibility."""
    if "difficult_boxes" not in ev:
        return "", ""
    k = ev["difficult_boxes"]
    line = (f"- Hidden bottles: {k} of {n_all_boxes} test boxes show less than {ev['visible_min']:g} of their silhouette "
            "(a wall, the cube, a distractor or the other bottle in front; `scene.visible_fractions`, from segmentation "
            "renders). As VOC's \"difficult\" they are left out of the AP (a detection on one is neither TP nor FP) and out "
            "of the recall below, and training gives their anchors no confidence target.\n")
    row = (f"| AP@0.5 counting the {k} hidden bottles as misses (the figure before labels recorded visibility) "
           f"| {ev['ap50_incl_hidden']} |\n") if "ap50_incl_hidden" in ev else ""
    return line, row


def conf_target_note(segs: list[dict], last_step: int) -> str:
    """The card's sentence when some segment trained the positives toward 1 (loss.py), else nothing."""
    spans = _spans(segs, last_step, "conf_target")
    if all(t == "iou" for t, _, _ in spans):
        return ""
    return (" Positives' confidence target by segment: " + "; ".join(f"{t} for steps {a}-{b}" for t, a, b in spans)
            + " (one = 1 instead of the IoU).")


def index_events(log_path: str, last_step: int) -> list[tuple[int, int]]:
    """(step, images) each time the run's training index changed size up to last_step, from the log's
    "# step S: index now N images" lines and the image count of its start and resume lines."""
    events = []
    for ln in open(log_path):
        m = re.match(r"# (?:\S+ \S+ (?:start|resume) at step (\d+), (\d+) images|step (\d+): index now (\d+) images)", ln)
        if not m:
            continue
        step, n = (int(m.group(1)), int(m.group(2))) if m.group(1) else (int(m.group(3)), int(m.group(4)))
        if step <= last_step and (not events or events[-1][1] != n):
            events.append((step, n))
    return events


def first_step_beyond(events: list[tuple[int, int]], n: int) -> int | None:
    """The first step at which the index held more than n images."""
    return next((s for s, k in events if k > n), None)


def growth_line(events: list[tuple[int, int]], n_before: int) -> str:
    """A card line for training shards that joined the index while the run trained (more than n_before images),
    or "" when none did."""
    later = [(s, k) for s, k in events if k > n_before]
    if not later:
        return ""
    start = [k for s, k in events if s < later[0][0]]
    return (f"- More training shards were rendered while the run trained and joined its index (ShardIndex.refresh): "
            f"{start[-1] if start else '?'} images before step {later[0][0]}, {later[-1][1]} from step {later[-1][0]}.\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--eval", required=True, help="evaluate.py --out json")
    ap.add_argument("--export-json", help="export.py's printed json, saved to a file")
    ap.add_argument("--status", default="early checkpoint, training in progress")
    ap.add_argument("--notes", default="", help="a paragraph on what the results mean, put under the table")
    ap.add_argument("--tract-bench", help="`aerograsp bench detect --json` output, saved to a file")
    ap.add_argument("--sitl-eval", help="sitl/eval_camera_detection.py --json output, saved to a file")
    ap.add_argument("--calibration", help="training/calibrate.py's printed json, saved to a file")
    ap.add_argument("--calibration-approx", help="the same of calibrate.py --iou approx")
    ap.add_argument("--out", default=os.path.join(ROOT, "models", "MODEL_CARD.md"))
    args = ap.parse_args(argv)
    import torch

    ck = torch.load(args.ckpt, map_location="cpu", weights_only=False)
    ev = json.load(open(args.eval))
    ex = json.load(open(args.export_json)) if args.export_json else {}
    # "at the time of this export": shards rendered later (a card rewritten afterwards) are not counted
    exported_at = os.path.getmtime(args.export_json or args.ckpt)
    shards = sorted(f for f in glob.glob(os.path.join(HERE, "data", "train", "shard_*", "labels.json"))
                    if os.path.getmtime(f) <= exported_at)
    n_train = sum(len(json.load(open(f))["images"]) for f in shards if "shard_sitl_" not in f)
    sitl = [f for f in shards if "shard_sitl_" in f]
    n_sitl = sum(len(json.load(open(f))["images"]) for f in sitl)
    n_sitl_pos = sum(1 for f in sitl for it in json.load(open(f))["images"] if it["boxes"])
    log_path = os.path.join(HERE, "runs", ck.get("run") or "r1", "log.txt")
    # the SITL shards joined the index after the training shards rendered before them (by file time)
    sitl_rendered = min((os.path.getmtime(f) for f in shards if "shard_sitl_" in f), default=None)
    n_train_then = sum(len(json.load(open(f))["images"]) for f in shards
                       if "shard_sitl_" not in f and sitl_rendered is not None and os.path.getmtime(f) < sitl_rendered)
    events = index_events(log_path, ck["step"])
    sitl_since = first_step_beyond(events, n_train_then)
    sitl_line = (f"- Plus {n_sitl} images of the SITL world itself (`training/gen_sitl_data.py`, {len(sitl)} shards, "
                 f"seeds 700000+): random poses around sitl's bottle on its cube, {n_sitl_pos} with the bottle fully "
                 f"visible (labelled by `sitl/aerograsp_sitl/camera_truth.py`), the rest with no bottle in view; "
                 f"partly visible frames dropped. In the run's index from step {'?' if sitl_since is None else sitl_since}.\n"
                 if sitl else "")
    shards = [f for f in shards if "shard_sitl_" not in f]
    test = sorted(glob.glob(os.path.join(HERE, "data", "test", "shard_*", "labels.json")))
    test_items = [it for f in test for it in json.load(open(f))["images"]][: ev["test_images"]]
    n_masked = sum(1 for it in test_items for v in it["angle_valid"] if not v)
    n_all_boxes = sum(len(it["boxes"]) for it in test_items)
    hidden, incl_hidden_row = hidden_line(ev, n_all_boxes)

    segs = run_segments(log_path, ck["step"])
    lr_segments = "; ".join(f"{lr:g} for steps {a}-{b}" for lr, a, b in _spans(segs, ck["step"], "lr")) or "0.01"
    hard = [f"{w:g} for steps {a}-{b}" for w, a, b in _spans(segs, ck["step"], "hard_neg")]
    prec = [f"{p} for steps {a}-{b}" for p, a, b in _spans(segs, ck["step"], "precision")]
    clip = [f"{c:g} for steps {a}-{b}" for c, a, b in _spans(segs, ck["step"], "clip")]
    threads = "/".join(sorted({str(sg["threads"]) for sg in segs})) or "1"

    latency = ("The onnxruntime latency above is Python's, measured while other jobs may run; the deployed path is "
               "tract in Rust, measured by `aerograsp bench detect` (docs/detector-performance.md).")
    if args.tract_bench:
        tb = json.load(open(args.tract_bench))
        rows = "".join(
            f"| tract, {r['threads']} thread(s) | {r['preprocess']['median_ms']:.2f} | {r['inference']['median_ms']:.2f} "
            f"({r['inference']['p99_ms']:.2f}) | {r['decode_nms']['median_ms']:.2f} | {r['total']['median_ms']:.2f} "
            f"({r['total']['p99_ms']:.2f}) | "
            + (f"{r['peer']['median_ms']:.2f} ({r['peer']['p99_ms']:.2f}) | {r['tract_over_ort']:.2f} |" if r.get("peer") else "- | - |")
            + "\n" for r in tb["runs"])
        latency = ("Latency of the deployed path, `aerograsp bench detect --json` (release build, "
                   f"{tb['iterations']} iterations after {tb['warmup']} warm-up, the shared 2-core build VM; "
                   "onnxruntime timed on the same file in the same run; ms, median (p99)):\n\n"
                   "| engine | preprocess | inference | decode+NMS | total | onnxruntime inference | tract/ort |\n"
                   "|---|---|---|---|---|---|---|\n" + rows +
                   "\nWhere the time goes: docs/detector-performance.md.")
    sitl_eval = ""
    if args.sitl_eval:
        se = json.load(open(args.sitl_eval))
        sitl_eval = (
            "\n## On SITL camera frames (`sitl/eval_camera_detection.py`)\n"
            f"{se['frames']} frames of the simulator's camera from a deterministic pose grid (tilts 0/30/60 deg, "
            f"distances 0.6-3 m; see sitl/README.md), {se['fully_visible_frames']} with the bottle fully visible; "
            f"score >= {se['score_threshold']}, a hit at exact IoU >= {se['iou_min']}:\n\n"
            "| metric | value |\n|---|---|\n"
            f"| bottle detected in fully visible frames | {se['detected_in_fully_visible']} of {se['fully_visible_frames']} "
            f"({100 * se['detection_rate']:.1f} %) |\n"
            f"| theta error median / p95 (matched) | {se['theta_err_median_deg']:.2f} / {se['theta_err_p95_deg']:.2f} deg |\n"
            f"| false positives per frame | {se['false_positives_per_frame']:.2f} |\n"
        )

    def lat(k):
        v = ev.get(k)
        return f"{v['median']} ({v['p99']})" if v else "not measured"

    text = TEMPLATE.format(
        head_extra=head_extra(ck.get("head", "linear"), grown_segment(segs))
        + low_rank_note(ck.get("ranks"), log_path),
        fine_output=(" Second output `preds_fine` float32 1x216x29x52, the contract's optional fine level (its sizes in"
                     " anchors.json `fine`)." if ck.get("head") in FINE_LEVEL_HEADS else ""), conf_note=conf_target_note(segs, ck["step"]),
        match_note=match_note(segs, ck["step"]),
        recovered_line=recovered_line(log_path), averaged=averaged_note(ck), calibration=calibration_note(args.calibration) + approx_calibration_note(args.calibration_approx),
        calibration_limit=CALIBRATION_LIMIT if args.calibration else "",
        status=args.status, step=ck["step"], run=ck.get("run"), size_mb=ex.get("size_mb", "?"),
        min_score=ev["min_score"],
        voting=(", then box voting (each kept box := the score-weighted mean of the candidates overlapping it by more "
                "than 0.4; training/README.md)") if ev.get("nms", {}).get("vote") else "", dec_err=f'{ex["max_px_contract_vs_train_decode"]:.1e}' if ex else "?",
        sizes=", ".join(f"{w:g}x{h:g}" for w, h in ck["sizes_px"]), ema=round(ck.get("ema_loss") or 0, 3),
        n_train=n_train, n_shards=len(shards), sitl_line=sitl_line, growth_line=growth_line(events, n_train_then + n_sitl), sitl_eval=sitl_eval, latency=latency, ck_images=ck.get("images"), n_masked=n_masked,
        n_all_boxes=n_all_boxes, hidden_line=hidden, incl_hidden_row=incl_hidden_row,
        n_test=ev["test_images"], ap50=ev["ap50_all_point"], ap50_interval=intervals(ev.get("bootstrap"), "ap50_all_point"),
        theta_interval=intervals(ev.get("bootstrap"), "theta_err_deg_median", "theta_err_deg_p95", digits=1),
        ap25=ev["ap25_all_point"], th_med=ev["theta_err_deg_median"], th_p95=ev["theta_err_deg_p95"],
        th_n=ev["theta_err_n"], size_rows=size_rows(ev.get("ap50_by_size")), lr_segments=lr_segments, hard_segments="; ".join(hard) or "0", clip_segments="; ".join(clip) or "1",
        precision_segments="; ".join(prec) or "fp32", failures=failure_table(ev.get("breakdown"), ev.get("theta_by_aspect"), ev.get("best_f1_at_iou50"), ev.get("theta_by_size_px"), ev.get("theta_by_score")), threads=threads, notes=(args.notes + "\n") if args.notes else "", lat1=lat("ort_1thread_ms"), lat2=lat("ort_2thread_ms"),
    )
    with open(args.out, "w") as f:
        f.write(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
