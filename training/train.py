"""Train Rotation-SqueezeDet on the rendered shards; resumes from training/runs/<run>/last.pt.

Schedule (SqueezeDet/the paper): SGD momentum 0.9, weight decay 1e-4, lr 0.01 with a linear warm-up,
halved every 10k steps, per-tensor gradient norm clip 1.0, batch 20; bf16 autocast where the CPU has it;
optionally a hard-negative confidence term (loss.py). Logs to runs/<run>/log.txt;
new shards rendered while it runs are picked up every 50 steps.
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


def lr_at(step: int, base: float, warmup: int) -> float:
    w = min(1.0, (step + 1) / warmup) if warmup > 0 else 1.0
    return base * w * (0.5 ** (step // 10000))


def bf16_supported(torch) -> bool:
    """Whether oneDNN runs bf16 natively here (AVX-512 BF16 / AMX); the probe is a private torch op, so a
    torch without it means no."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def save(path: str, obj) -> None:
    import torch

    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", default="r1")
    ap.add_argument("--data", default=os.path.join(HERE, "data", "train"))
    ap.add_argument("--anchors", default=os.path.join(HERE, "data", "anchors_kmeans.json"),
                    help="k-means sizes, read at the first start only (then kept in the run)")
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--batch", type=int, default=20)
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--full-every", type=int, default=4, help="every n-th step is a full 240x424 batch")
    ap.add_argument("--ckpt-every", type=int, default=25)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--hard-neg", type=float, default=0.0,
                    help="weight of the hard-negative confidence term (loss.py); 0 is SqueezeDet's loss alone")
    ap.add_argument("--clip-norm", type=float, default=1.0,
                    help="clip each parameter's gradient to this norm (SqueezeDet's MAX_GRAD_NORM = 1, per variable); "
                         "0 turns clipping off")
    ap.add_argument("--min-pos", type=int, default=1,
                    help="positives per GT at least: tops a small bottle up with its next best anchors (data.Matcher)")
    ap.add_argument("--theta-weight", type=float, default=1.0,
                    help="multiplies the angle term of the box loss (1 = SqueezeDet's; aerograsp_train/loss.py)")
    ap.add_argument("--conf-target", choices=["iou", "one"], default="iou",
                    help="what a positive anchor's confidence is trained toward: its box's IoU (SqueezeDet) or 1")
    ap.add_argument("--head", choices=["linear", "fine", "p8", "p8td", "p8td64"], default=None,
                    help="head design (model.py); default: the checkpoint's, or linear for a new run. "
                         "A fine, p8, p8td or p8td64 head given for a linear checkpoint grows it (model.grow)")
    ap.add_argument("--branch-lr-mult", type=float, default=10.0,
                    help="learning-rate multiplier of the fine head's own branch (model.param_groups)")
    ap.add_argument("--low-rank", default=None, metavar="NAME=RANK,...",
                    help="factorize plain 1x1 output convs, e.g. head=96,p8_out=48 (aerograsp_train/lowrank.py); for "
                         "a checkpoint without them they start from the outputs on calibration training images")
    ap.add_argument("--calib-images", type=int, default=200, help="training images the low-rank factors start from")
    ap.add_argument("--precision", choices=["auto", "bf16", "fp32"], default="auto",
                    help="bf16 autocast (fp32 master weights) where the CPU has AVX-512 BF16 or on a GPU; auto picks it then")
    ap.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                    help="where the model trains; auto: cuda where torch sees a GPU, else cpu (checkpoints load on either)")
    ap.add_argument("--workers", type=int, default=1,
                    help="processes making batches ahead (a GPU outruns one); above 1 the index is fixed at start, "
                         "so shards rendered later join only at the next resume")
    args = ap.parse_args(argv)

    import numpy as np
    import torch
    from tqdm import tqdm

    from aerograsp_train import anchors as A
    from aerograsp_train.data import BatchMaker, ShardIndex, load_image, spread
    from aerograsp_train.loss import squeezedet_loss
    from aerograsp_train.lowrank import factorize, parse_ranks
    from aerograsp_train.model import FINE_LEVEL_HEADS, RotationSqueezeDet, grow, param_groups

    torch.set_num_threads(args.threads)
    if args.workers < 1:
        print(f"train: --workers {args.workers}: want at least 1", file=sys.stderr)
        return 2
    auto = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(auto if args.device == "auto" else args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("train: --device cuda, but torch sees no GPU", file=sys.stderr)
        return 2
    run_dir = os.path.join(HERE, "runs", args.run)
    os.makedirs(run_dir, exist_ok=True)
    last = os.path.join(run_dir, "last.pt")
    ck = torch.load(last, map_location="cpu", weights_only=False) if os.path.exists(last) else None
    ck_head = ck.get("head", "linear") if ck else None
    head = args.head or ck_head or "linear"
    ck_ranks = ck.get("ranks", {}) if ck else {}
    try:
        ranks = parse_ranks(args.low_rank) if args.low_rank is not None else ck_ranks
    except ValueError as e:
        print(f"train: --low-rank: {e}", file=sys.stderr)
        return 2
    if ranks != ck_ranks and (ck is None or ck_ranks):
        print(f"train: --low-rank {args.low_rank!r}: " + ("factorizing needs a trained checkpoint" if ck is None else
              f"{last} is already factorized as {ck_ranks}"), file=sys.stderr)
        return 2
    # moved before the optimizer exists, so its state (loaded below) lands on the parameters' device
    model = RotationSqueezeDet(head=head, ranks=ck_ranks).to(device, memory_format=torch.channels_last)
    bf16 = args.precision == "bf16" or (args.precision == "auto" and (device.type == "cuda" or bf16_supported(torch)))
    opt = torch.optim.SGD(param_groups(model, args.branch_lr_mult), lr=args.lr, momentum=0.9, weight_decay=1e-4)
    step = 0
    if ck is not None:
        if head == ck_head:
            model.load_state_dict(ck["model"])
            opt.load_state_dict(ck["opt"])
            for g, want in zip(opt.param_groups, param_groups(model, args.branch_lr_mult)):
                g["lr_mult"] = want["lr_mult"]  # the saved state carries the old value; this resume's wins
        elif ck_head == "linear":
            grow(model, ck, opt)
        else:
            print(f"train: {last} has a {ck_head} head; it cannot become {head}", file=sys.stderr)
            return 1
        step = ck["step"]
        sizes = ck["sizes_px"]
        resumed = True
    else:
        sizes = A.load(args.anchors)["sizes_px"]
        torch.manual_seed(args.seed)
        resumed = False
    with open(os.path.join(run_dir, "anchors_sizes.json"), "w") as f:
        json.dump(dict(sizes_px=sizes), f)
    index = ShardIndex(args.data)
    if not index.items:
        print(f"train: no finished shards under {args.data}", file=sys.stderr)
        return 1
    if ranks != ck_ranks:
        calib = spread(index.items, args.calib_images)
        dropped = factorize(model, ranks, (torch.from_numpy(load_image(it["path"]))[None].to(device) for it in calib))
        model.to(device, memory_format=torch.channels_last)
        # the untouched parameters keep their momentum; the new factors start without
        new_opt = torch.optim.SGD(param_groups(model, args.branch_lr_mult), lr=args.lr, momentum=0.9, weight_decay=1e-4)
        for g in new_opt.param_groups:
            for p in g["params"]:
                if p in opt.state:
                    new_opt.state[p] = opt.state[p]
        opt = new_opt
        factor_note = (f"# step {step}: factorized {ranks} from {len(calib)} training images, output variance dropped "
                       f"{ {k: round(v, 5) for k, v in dropped.items()} }\n")
    else:
        factor_note = ""
    maker = BatchMaker(index, sizes, args.batch, args.seed, args.full_every, args.min_pos, fine=head in FINE_LEVEL_HEADS)
    log = open(os.path.join(run_dir, "log.txt"), "a")
    log.write(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} {'resume' if resumed else 'start'} at step {step}, "
              f"{len(index.items)} images, {sum(int(it['difficult'].sum()) for it in index.items)} hidden boxes ignored, "
              f"{'bf16' if bf16 else 'fp32'} on {device}, args {vars(args)}\n")
    log.write(factor_note)
    log.flush()
    import signal

    stop = {"sig": None}

    def on_signal(signum, _frame):
        stop["sig"] = signum  # finish the step, save, exit: a kill by pid loses nothing

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    model.train()
    ema = None
    bar = tqdm(total=args.steps, initial=step, dynamic_ncols=True, mininterval=10, file=sys.stdout)
    t_last = time.time()
    # The next batch is made on a worker thread while this one trains (PNG decoding and numpy release
    # the GIL): s_data is now the wait for it. One worker, so `maker` is never used concurrently, and
    # each batch still depends only on (seed, step), so a resumed run draws what it would have.
    # With --workers N > 1, MadeAhead's N processes each hold their own copy instead.
    from concurrent.futures import ThreadPoolExecutor

    ahead = MadeAhead(maker, args.workers, step) if args.workers > 1 else None
    if ahead is None:
        prefetch = ThreadPoolExecutor(max_workers=1, thread_name_prefix="batch")
        pending = prefetch.submit(maker.make, step)
    while step < args.steps:
        t0 = time.time()
        if ahead is not None:
            batch = ahead.take(step)
            t_data = time.time() - t0
        else:
            batch = pending.result()
            t_data = time.time() - t0
            if step % 50 == 0 and index.refresh():
                log.write(f"# step {step}: index now {len(index.items)} images\n")
            pending = prefetch.submit(maker.make, step + 1)
        lr = lr_at(step, args.lr, args.warmup)
        for g in opt.param_groups:
            g["lr"] = lr * g.get("lr_mult", 1.0)
        # channels_last + bf16 autocast: 0.67 -> 0.23 s for forward+backward of a crop batch on this
        # 2-core AVX-512 BF16 machine (oneDNN); weights, BN statistics and the loss stay fp32.
        image = torch.from_numpy(batch["image"]).to(device).contiguous(memory_format=torch.channels_last)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            preds = model(image)
        preds = tuple(p.float().contiguous() for p in preds) if isinstance(preds, tuple) else preds.float().contiguous()
        loss, parts = squeezedet_loss(preds, batch, hard_neg=args.hard_neg, conf_target=args.conf_target,
                                      theta_weight=args.theta_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if args.clip_norm > 0:
            for p in model.parameters():
                if p.grad is not None:
                    torch.nn.utils.clip_grad_norm_([p], args.clip_norm)
        opt.step()
        step += 1
        lv = float(loss.detach())  # float() of a grad-tracking tensor warns on every resume
        if not np.isfinite(lv):
            log.write(f"# step {step}: non-finite loss, stopping without saving\n")
            log.close()
            if ahead is not None:
                ahead.close()
            return 2
        ema = lv if ema is None else 0.95 * ema + 0.05 * lv
        dt = time.time() - t_last
        t_last = time.time()
        bar.set_postfix(loss=f"{ema:.3f}", iou=f"{parts['mean_iou']:.2f}", lr=f"{lr:.4f}")
        bar.update(1)
        log.write(json.dumps(dict(step=step, loss=round(lv, 4), ema=round(ema, 4), lr=lr, full=batch["full"],
                                  s_step=round(dt, 2), s_data=round(t_data, 2),
                                  **{k: round(v, 4) for k, v in parts.items()})) + "\n")
        log.flush()
        if step % args.ckpt_every == 0 or step == args.steps or stop["sig"] is not None:
            save(last, dict(model=model.state_dict(), opt=opt.state_dict(), head=head, ranks=ranks, step=step, sizes_px=sizes, run=args.run,
                            images=len(index.items), ema_loss=ema))
            if step % 500 == 0:
                shutil.copy(last, os.path.join(run_dir, f"step_{step:06d}.pt"))
        if stop["sig"] is not None:
            log.write(f"# step {step}: signal {stop['sig']}, saved {last}, stopping\n")
            break
    bar.close()
    log.close()
    if ahead is not None:
        ahead.close()
    return 0


_WORKER_MAKER = None


def _make_in_worker(step: int):
    return _WORKER_MAKER.make(step)


class MadeAhead:
    """Batches made `workers` steps ahead in forked processes, each with its own copy of the BatchMaker.
    A batch still depends only on (seed, step) and the index, so the run draws what one thread would have."""

    def __init__(self, maker, workers: int, step: int):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        global _WORKER_MAKER
        _WORKER_MAKER = maker  # inherited by fork, never pickled
        self.pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork"))
        self.depth = workers
        self.pending = {s: self.pool.submit(_make_in_worker, s) for s in range(step, step + workers)}

    def take(self, step: int):
        batch = self.pending.pop(step).result()
        self.pending[step + self.depth] = self.pool.submit(_make_in_worker, step + self.depth)
        return batch

    def close(self):
        self.pool.shutdown(wait=False, cancel_futures=True)


if __name__ == "__main__":
    raise SystemExit(main())
