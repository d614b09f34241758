"""Average the weights of a run's checkpoints (SWA's uniform average) into one exportable checkpoint.

At a small constant learning rate neighbouring checkpoints sit in one basin and differ mostly by the
noise of the last steps; their mean is usually a little better than any one of them (Izmailov et al.
2018, "Averaging weights leads to wider optima"). The average of BatchNorm running statistics is not
the statistics of the averaged network, so `--bn reestimate` (the default, SWA's `bn_update`) measures
them again: the BN layers are reset and run in train mode, cumulatively (momentum None), over batches
drawn as train.py draws them (crops and full frames, flips), at steps far past any training run's.
`--bn average` keeps the mean of the checkpoints' own statistics instead.

The result has no optimizer state, so train.py cannot resume from it; export.py reads it as any
checkpoint. It records what it averaged (`averaged_from`, `bn`).

    training/.venv/bin/python training/average.py --run r24 --first 40500 --last 43500 --out /tmp/avg.pt
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
HERE = os.path.dirname(os.path.abspath(__file__))

BN_SEED_STEP = 10_000_000  # batches for the statistics come from steps no run reaches


def mean_state(states: list[dict]) -> dict:
    """The element-wise mean of state dicts with the same keys and shapes; integer buffers (BN's
    num_batches_tracked) take the last one's value."""
    import torch

    if not states:
        raise ValueError("nothing to average")
    keys = list(states[0])
    for i, s in enumerate(states[1:], 1):
        if list(s) != keys:
            missing = sorted(set(keys) ^ set(s))
            raise ValueError(f"checkpoint {i} has different parameters: {missing[:3]}")
    out = {}
    for k in keys:
        ts = [s[k] for s in states]
        for i, t in enumerate(ts):
            if t.shape != ts[0].shape:
                raise ValueError(f"{k}: checkpoint {i} has shape {tuple(t.shape)}, checkpoint 0 {tuple(ts[0].shape)}")
        if ts[0].is_floating_point():
            out[k] = torch.stack([t.double() for t in ts]).mean(0).to(ts[0].dtype)
        else:
            out[k] = ts[-1].clone()
    return out


def same_design(cks: list[dict], paths: list[str]) -> None:
    """Checkpoints can be averaged only with one head, one set of ranks and one set of anchor sizes."""
    for key in ("head", "ranks", "sizes_px"):
        first = cks[0].get(key)
        for ck, path in zip(cks[1:], paths[1:]):
            if ck.get(key) != first:
                raise ValueError(f"{path}: {key} {ck.get(key)!r} differs from {paths[0]}'s {first!r}")


def reestimate_bn(model, batches) -> int:
    """Reset every BatchNorm's statistics and measure them over `batches` (cumulative average); returns
    the number of batches seen."""
    import torch

    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    saved = [m.momentum for m in bns]
    for m in bns:
        m.reset_running_stats()
        m.momentum = None
    was_training = model.training
    model.train()
    n = 0
    with torch.no_grad():
        for image in batches:
            model(image)
            n += 1
    for m, mom in zip(bns, saved):
        m.momentum = mom
    model.train(was_training)
    return n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--first", type=int, required=True, help="first step to average (a multiple of 500)")
    ap.add_argument("--last", type=int, required=True, help="last step to average, inclusive")
    ap.add_argument("--every", type=int, default=500)
    ap.add_argument("--bn", choices=["reestimate", "average"], default="reestimate")
    ap.add_argument("--bn-batches", type=int, default=50)
    ap.add_argument("--data", default=os.path.join(HERE, "data", "train"))
    ap.add_argument("--runs", default=os.path.join(HERE, "runs"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.first > args.last or args.every <= 0:
        print(f"average: --first {args.first} --last {args.last} --every {args.every} names no steps", file=sys.stderr)
        return 2
    steps = list(range(args.first, args.last + 1, args.every))
    paths = [os.path.join(args.runs, args.run, f"step_{s:06d}.pt") for s in steps]
    missing = [p for p in paths if not os.path.exists(p)]
    if missing:
        print(f"average: {len(missing)} checkpoint(s) missing, first {missing[0]}", file=sys.stderr)
        return 1

    import torch

    from aerograsp_train.data import BatchMaker, ShardIndex
    from aerograsp_train.model import FINE_LEVEL_HEADS, RotationSqueezeDet

    torch.set_num_threads(args.threads)
    cks = [torch.load(p, map_location="cpu", weights_only=False) for p in paths]
    try:
        same_design(cks, paths)
        state = mean_state([ck["model"] for ck in cks])
    except ValueError as e:
        print(f"average: {e}", file=sys.stderr)
        return 1
    head, ranks, sizes = cks[0].get("head", "linear"), cks[0].get("ranks") or {}, cks[0]["sizes_px"]
    model = RotationSqueezeDet(head=head, ranks=ranks)
    model.load_state_dict(state)
    seen = 0
    if args.bn == "reestimate":
        index = ShardIndex(args.data)
        if not index.items:
            print(f"average: no finished shards under {args.data}", file=sys.stderr)
            return 1
        # train.py's default batch size, seed and full-frame share, and r24's min_pos (targets only: BN never sees them)
        maker = BatchMaker(index, sizes, batch=20, seed=7, full_every=4, min_pos=5, fine=head in FINE_LEVEL_HEADS)
        seen = reestimate_bn(model, (torch.from_numpy(maker.make(BN_SEED_STEP + i)["image"])
                                     for i in range(args.bn_batches)))
    out = dict(model=model.state_dict(), head=head, ranks=ranks, step=steps[-1], sizes_px=sizes, run=args.run,
               images=cks[-1].get("images"), ema_loss=cks[-1].get("ema_loss"), averaged_from=steps,
               bn=args.bn if args.bn == "average" else f"reestimated on {seen} training batches")
    tmp = args.out + ".tmp"
    torch.save(out, tmp)
    os.replace(tmp, args.out)
    print(f"average: {len(steps)} checkpoints of {args.run} ({steps[0]}..{steps[-1]}), BN {out['bn']} -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
