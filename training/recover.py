"""Rebuild a resumable training checkpoint from an exported ONNX model, for when a run's checkpoints are gone.

training/runs/ is git-ignored, so a lost machine loses every checkpoint; the committed ONNX file is then the
only copy of the weights. export.py folded each BatchNorm into its conv (W' = W * g / s, b' = beta - m * g / s,
s = sqrt(running_var + eps)), so this unfolds it:

- convs without BN (the output convs, also factorized ones) are copied as they are;
- a ConvBN gets W' back as its conv weight, rescaled per output channel to the norm of the conv's
  Kaiming init, and BN statistics measured on calibration images, with gamma and beta chosen so that
  the eval-mode network is the ONNX one again. In train mode BN uses batch statistics, which are close
  to those for training batches, so the first training steps see nearly the exported network.

What folding lost cannot come back. The conv's own scale is gone: BN makes the network invariant to it,
but the learning rate acts on it, so the init norm used here is a guess. The momentum buffers are gone
too, and training starts with zero momentum. The checkpoint says it was recovered (`recovered_from`), and
so does the run's log, which the model card reads.

    training/.venv/bin/python training/recover.py --run r23 --source-run r18 --step 33000
    RUN=r23 HARD_NEG=20 LR=0.006 MIN_POS=5 THREADS=2 nohup training/train_bg.sh >/dev/null 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def head_of(names: set[str], shapes: dict) -> tuple[str, dict]:
    """The model.py head design and low-rank ranks an exported graph's initializer names imply."""
    if "net.p8_top.weight" in names:
        head = "p8td" if shapes["net.p8_top.weight"][0] == 128 else "p8td64"
    elif "net.p8_dw.weight" in names:
        head = "p8"
    elif "net.fine_reduce.weight" in names:
        head = "fine"
    else:
        head = "linear"
    ranks = {name: shapes[f"net.{name}.0.weight"][0] for name in ("head", "p8_out") if f"net.{name}.0.weight" in names}
    return head, ranks


def source_of(name: str, convbns: set[str]) -> str | None:
    """The ONNX initializer a model parameter starts from: a ConvBN's conv weight is the folded weight and its
    BN bias the folded bias (gamma, running mean and variance start as the identity: None); any other
    parameter has its own."""
    owner, _, leaf = name.rpartition(".")
    base, _, part = owner.rpartition(".")
    if base not in convbns or part not in ("conv", "bn"):
        return f"net.{name}"
    if (part, leaf) == ("conv", "weight"):
        return f"net.{base}.weight"
    if (part, leaf) == ("bn", "bias"):
        return f"net.{base}.bias"
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--onnx", default=os.path.join(ROOT, "models", "rotation_squeezedet.onnx"))
    ap.add_argument("--anchors", default=os.path.join(ROOT, "models", "anchors.json"))
    ap.add_argument("--run", required=True, help="the new run; training/runs/RUN must not hold a last.pt")
    ap.add_argument("--source-run", required=True, help="the run the ONNX file was exported from (the model card says)")
    ap.add_argument("--step", type=int, required=True, help="the step it was exported at (the model card says)")
    ap.add_argument("--data", default=os.path.join(HERE, "data", "train"))
    ap.add_argument("--calib-images", type=int, default=200)
    args = ap.parse_args(argv)

    import numpy as np
    import onnx
    import onnxruntime as ort
    import torch
    from onnx import numpy_helper

    from aerograsp_train import anchors as A
    from aerograsp_train.data import ShardIndex, load_image, spread
    from aerograsp_train.model import ConvBN, FINE_LEVEL_HEADS, ExportWrapper, RotationSqueezeDet, fuse

    torch.set_num_threads(max(1, int(os.environ.get("OMP_NUM_THREADS", "1"))))
    run_dir = os.path.join(HERE, "runs", args.run)
    last = os.path.join(run_dir, "last.pt")
    if os.path.exists(last):
        print(f"recover: {last} exists; pick a new run name", file=sys.stderr)
        return 1
    try:
        graph = onnx.load(args.onnx).graph
        sizes = json.load(open(args.anchors))["sizes_px"]
    except (OSError, ValueError, KeyError) as e:
        print(f"recover: cannot read {args.onnx} / {args.anchors}: {e}", file=sys.stderr)
        return 1
    weights = {i.name: np.array(numpy_helper.to_array(i)) for i in graph.initializer}
    head, ranks = head_of(set(weights), {k: v.shape for k, v in weights.items()})
    model = RotationSqueezeDet(head=head, ranks=ranks)
    convbns = {n: m for n, m in model.named_modules() if isinstance(m, ConvBN)}

    # 1. the folded network in the model's own modules: BN as identity (mean 0, var 1 - eps, gamma 1, beta b')
    state = model.state_dict()
    sources = {name: source_of(name, set(convbns)) for name in state}
    for name, src in sources.items():
        if src is None:
            continue
        if src not in weights:
            print(f"recover: {args.onnx} has no {src} for the {head} model's {name}", file=sys.stderr)
            return 1
        if weights[src].shape != tuple(state[name].shape):
            print(f"recover: {args.onnx}: {src} is {list(weights[src].shape)}, the {head} model's {name} wants "
                  f"{list(state[name].shape)}", file=sys.stderr)
            return 1
    with torch.no_grad():
        for name, p in state.items():
            src = sources[name]
            if name.endswith(".bn.weight"):
                p.fill_(1.0)
            elif name.endswith(".bn.running_mean"):
                p.zero_()
            elif name.endswith(".bn.running_var"):
                p.fill_(1.0 - convbns[name.rsplit(".", 2)[0]].bn.eps)
            elif src is not None:
                p.copy_(torch.from_numpy(weights[src]))
    loaded = {src for src in sources.values() if src is not None}
    left = sorted(k for k in weights if k.startswith("net.") and k not in loaded)
    if left:
        print(f"recover: {args.onnx} has weights the {head} model does not: {left}", file=sys.stderr)
        return 1
    model.eval()

    # 2. each ConvBN's pre-BN statistics on calibration images (the folded net is exact in eval mode)
    index = ShardIndex(args.data)
    if not index.items:
        print(f"recover: no finished shards under {args.data} to calibrate on", file=sys.stderr)
        return 1
    calib = spread(index.items, args.calib_images)
    sums = {n: [0, 0.0, 0.0] for n in convbns}

    def hook(name):
        def record(_mod, _inp, out):
            y = out.detach().double().transpose(0, 1).reshape(out.shape[1], -1)
            s = sums[name]
            s[0] += y.shape[1]
            s[1] = s[1] + y.sum(1)
            s[2] = s[2] + (y * y).sum(1)
        return record

    handles = [m.conv.register_forward_hook(hook(n)) for n, m in convbns.items()]
    with torch.no_grad():
        for it in calib:
            model(torch.from_numpy(load_image(it["path"]))[None])
    for h in handles:
        h.remove()

    # 3. unfold: conv weight W'/c (c: its norm over the init norm), BN(y) = c y + b' for the measured statistics
    with torch.no_grad():
        for n, m in convbns.items():
            cnt, s1, s2 = sums[n]
            mu = s1 / cnt
            var = (s2 / cnt - mu * mu).clamp(min=0)
            w = m.conv.weight.double()
            norm = w.flatten(1).norm(dim=1).clamp(min=1e-12)
            c = norm / (2.0 ** 0.5)  # model.ConvBN's Kaiming init (variance 2 / fan_in) has E|w_row|^2 = 2
            bn = m.bn
            b_fold = bn.bias.double().clone()
            m.conv.weight.copy_((w / c.view(-1, *[1] * (w.dim() - 1))).float())
            bn.running_mean.copy_((mu / c).float())
            bn.running_var.copy_((var / (c * c)).float())
            bn.weight.copy_((c * torch.sqrt(var / (c * c) + bn.eps)).float())
            bn.bias.copy_((mu + b_fold).float())

    # 4. checks: the rebuilt model (eval) and its re-export equal the ONNX file; train-mode drift reported
    levels = A.levels(sizes, A.IMAGE_HW, head in FINE_LEVEL_HEADS)
    offsets = [A.export_offsets(*lv) for lv in levels]
    wrapper = ExportWrapper(fuse(model), *offsets).eval()
    sess = ort.InferenceSession(args.onnx, providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    x = torch.from_numpy(load_image(index.items[-1]["path"]))[None]
    with torch.no_grad():
        ours = wrapper(x)
        ours = ours if isinstance(ours, tuple) else (ours,)
        batch = torch.stack([torch.from_numpy(load_image(it["path"])) for it in spread(index.items, 20, start=1)])
        ref_eval = model(batch)
        calibrated = {k: v.clone() for k, v in model.state_dict().items()}
        model.train()
        got_train = model(batch)  # batch statistics; this also moves the running ones, put back below
        model.load_state_dict(calibrated)
        model.eval()
    theirs = sess.run(names, {"image": x.numpy()})
    err_onnx = max(float(np.abs(a.numpy() - b).max()) for a, b in zip(ours, theirs))
    pairs = zip(ref_eval, got_train) if isinstance(ref_eval, tuple) else [(ref_eval, got_train)]
    # relative RMS change of each output under batch statistics
    drift = max(float((a - b).pow(2).mean().sqrt() / a.pow(2).mean().sqrt()) for a, b in pairs)
    scale = max(float(np.abs(t).max()) for t in theirs)
    if err_onnx > 1e-3 * max(1.0, scale):
        print(f"recover: rebuilt model differs from {args.onnx} by {err_onnx:.3g}", file=sys.stderr)
        return 1
    return _save(args, model, head, ranks, sizes, len(index.items), err_onnx, drift, last, run_dir)


def _commit_of(path: str) -> str | None:
    """The last commit that changed `path` (where its card and training history are), if git knows it."""
    import subprocess

    try:
        out = subprocess.run(["git", "log", "-1", "--format=%h", "--", os.path.abspath(path)], cwd=ROOT,
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def _save(args, model, head, ranks, sizes, n_images, err_onnx, drift, last, run_dir) -> int:
    import torch

    from aerograsp_train.model import param_groups

    os.makedirs(run_dir, exist_ok=True)
    opt = torch.optim.SGD(param_groups(model, 10.0), lr=0.01, momentum=0.9, weight_decay=1e-4)
    src = os.path.relpath(args.onnx, ROOT)
    commit = _commit_of(args.onnx)
    ck = dict(model=model.state_dict(), opt=opt.state_dict(), head=head, ranks=ranks, step=args.step, sizes_px=sizes,
              run=args.run, images=n_images, ema_loss=None,
              recovered_from=dict(onnx=src, commit=commit, source_run=args.source_run, step=args.step))
    tmp = last + ".tmp"
    torch.save(ck, tmp)
    os.replace(tmp, last)
    shutil.copy(last, os.path.join(run_dir, f"step_{args.step:06d}.pt"))  # as train.py keeps them: branch.py starts there
    with open(os.path.join(run_dir, "anchors_sizes.json"), "w") as f:
        json.dump(dict(sizes_px=sizes), f)
    with open(os.path.join(run_dir, "log.txt"), "a") as f:
        f.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} recovered at step {args.step} from {src}"
                + (f" of commit {commit}" if commit else "") + " "
                f"(run {args.source_run}): BN unfolded, statistics from {args.calib_images} training images, "
                f"momentum zero; steps 0-{args.step} are {args.source_run}'s\n")
    print(json.dumps(dict(run=args.run, step=args.step, head=head, ranks=ranks, max_abs_vs_onnx=err_onnx,
                          rel_rms_train_vs_eval_mode=drift)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
