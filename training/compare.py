"""Is model B better than model A on the same images, or is the difference the draw of images?

Takes the records two `evaluate.py --records R.npz` runs saved on the same split and resamples the images
with replacement, the same draw for both models (a paired bootstrap: the images that are hard for one are
hard for the other, so the difference is far steadier than either figure). Prints, as JSON, each model's
AP@0.5 and theta median / p95, the difference B - A with its percentile interval and standard error, and the
share of draws in which B's AP is higher.

    training/.venv/bin/python training/evaluate.py --data D --max-images 2000 --records /tmp/a.npz [--onnx ...]
    training/.venv/bin/python training/evaluate.py --data D --max-images 2000 --records /tmp/b.npz --onnx B.onnx ...
    training/.venv/bin/python training/compare.py /tmp/a.npz /tmp/b.npz
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import evaluate as E  # noqa: E402


class RecordsError(ValueError):
    pass


def load_records(path: str) -> dict:
    """The arrays of one records file, checked: every key present and every index inside the image list."""
    import numpy as np

    try:
        with np.load(path, allow_pickle=False) as z:
            r = {k: z[k] for k in E.RECORD_KEYS if k in z.files}
    except (OSError, EOFError, ValueError) as e:
        raise RecordsError(f"{path}: cannot read records ({e})") from e
    missing = [k for k in E.RECORD_KEYS if k not in r]
    if missing:
        raise RecordsError(f"{path}: not an evaluate.py --records file (no {', '.join(missing)})")
    n_img = len(r["images"])
    if len(r["gts_per_image"]) != n_img:
        raise RecordsError(f"{path}: gts_per_image has {len(r['gts_per_image'])} entries for {n_img} images")
    for key, match in (("det_image", ("det_score", "det_tp")), ("theta_image", ("theta_deg",))):
        for other in match:
            if len(r[other]) != len(r[key]):
                raise RecordsError(f"{path}: {other} has {len(r[other])} entries, {key} {len(r[key])}")
        bad = np.nonzero((r[key] < 0) | (r[key] >= n_img))[0]
        if len(bad):
            raise RecordsError(f"{path}: {key}[{bad[0]}] = {r[key][bad[0]]} is not an image index (0..{n_img - 1})")
    return r


def same_images(a: dict, b: dict, path_a: str, path_b: str) -> None:
    """A paired comparison means nothing on different images: name the first that differs."""
    ia, ib = list(a["images"]), list(b["images"])
    if len(ia) != len(ib):
        raise RecordsError(f"{path_a} has {len(ia)} images, {path_b} {len(ib)}: evaluate both on the same split "
                           "with the same --max-images")
    for k, (x, y) in enumerate(zip(ia, ib)):
        if x != y:
            raise RecordsError(f"image {k} is {x} in {path_a} but {y} in {path_b}")


def _prepared(r: dict) -> dict:
    return E._prepare(r["det_image"], r["det_score"], r["det_tp"], r["gts_per_image"], r["theta_image"],
                      r["theta_deg"])


def _point(p: dict, n_img: int):
    import numpy as np

    return E._figures(p, np.ones(n_img, dtype=np.int64))


def paired_bootstrap(a: dict, b: dict, resamples: int = 2000, seed: int = 0, level: float = 0.95) -> dict:
    """Both models' figures and B - A on the full split, and over `resamples` draws of the images (the same draw
    for both); a draw in which either model has no angle error is left out of the theta differences."""
    import numpy as np

    n_img = len(a["gts_per_image"])
    pa, pb = _prepared(a), _prepared(b)
    (ap_a, med_a, p95_a), (ap_b, med_b, p95_b) = _point(pa, n_img), _point(pb, n_img)
    rng = np.random.default_rng(seed)
    d_ap, d_med, d_p95 = [], [], []
    for _ in range(resamples):
        counts = np.bincount(rng.integers(0, n_img, n_img), minlength=n_img)
        fa, fb = E._figures(pa, counts), E._figures(pb, counts)
        d_ap.append(fb[0] - fa[0])
        if fa[1] is not None and fb[1] is not None:
            d_med.append(fb[1] - fa[1])
            d_p95.append(fb[2] - fa[2])

    def diff(x, y):
        return None if x is None or y is None else round(y - x, 4)

    def r(v):
        return None if v is None else round(v, 4)

    return dict(
        images=n_img, resamples=resamples, level=level, seed=seed, unit="image",
        a=dict(ap50_all_point=r(ap_a), theta_err_deg_median=r(med_a), theta_err_deg_p95=r(p95_a)),
        b=dict(ap50_all_point=r(ap_b), theta_err_deg_median=r(med_b), theta_err_deg_p95=r(p95_b)),
        b_minus_a=dict(
            ap50_all_point=dict(value=diff(ap_a, ap_b), **(E.interval(d_ap, level) or {}),
                                share_b_higher=round(float(np.mean(np.asarray(d_ap) > 0)), 4) if d_ap else None),
            theta_err_deg_median=dict(value=diff(med_a, med_b), **(E.interval(d_med, level) or {})),
            theta_err_deg_p95=dict(value=diff(p95_a, p95_b), **(E.interval(d_p95, level) or {})),
        ),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="records of model A (the reference, e.g. the committed model)")
    ap.add_argument("b", help="records of model B (the candidate)")
    ap.add_argument("--resamples", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="write the JSON result here too")
    args = ap.parse_args(argv)
    if args.resamples < 1:
        print(f"compare: --resamples {args.resamples}: need at least one draw", file=sys.stderr)
        return 2
    if args.out and not os.path.isdir(os.path.dirname(os.path.abspath(args.out))):
        print(f"compare: --out {args.out}: no such directory", file=sys.stderr)
        return 2
    try:
        a, b = load_records(args.a), load_records(args.b)
        same_images(a, b, args.a, args.b)
    except RecordsError as e:
        print(f"compare: {e}", file=sys.stderr)
        return 1
    if len(a["images"]) == 0:
        print(f"compare: {args.a}: no images", file=sys.stderr)
        return 1
    out = paired_bootstrap(a, b, resamples=args.resamples, seed=args.seed)
    out["a"], out["b"] = dict(records=args.a, **out["a"]), dict(records=args.b, **out["b"])
    E.emit(out, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
