"""Start run DST as a branch of run SRC at a saved step, to compare a change on the same batches.

A batch depends only on (seed, step), so a branch resumed with another loss or learning rate sees
exactly the images its parent saw from that step on: the two evaluated at the same later step differ
only by the change. Copies SRC/step_N.pt to DST/last.pt with the anchors, and SRC's log up to step N
(the card reads the schedule from the log), then a line saying where the branch came from.

    training/.venv/bin/python training/branch.py r2 r4 11500 --why "base lr 0.003 instead of 0.001"
    RUN=r4 HARD_NEG=10 LR=0.003 THREADS=1 nohup training/train_bg.sh > /dev/null 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import sys

HERE = os.path.dirname(os.path.abspath(__file__))


def log_up_to(lines: list[str], step: int) -> list[str]:
    """The log lines of a run up to and including `step`: JSON step records and `#` lines that name a
    later step (a resume at it, a stop after it) are dropped; other comments are kept."""
    out = []
    for line in lines:
        if line.startswith("{"):
            try:
                if json.loads(line)["step"] > step:
                    continue
            except (ValueError, KeyError):
                continue
        else:
            m = re.search(r"at step (\d+)|^# step (\d+)", line)
            if m and int(m.group(1) or m.group(2)) > step:
                continue
        out.append(line)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("step", type=int)
    ap.add_argument("--why", required=True, help="what the branch changes, written into its log")
    ap.add_argument("--runs", default=os.path.join(HERE, "runs"))
    args = ap.parse_args(argv)
    src, dst = os.path.join(args.runs, args.src), os.path.join(args.runs, args.dst)
    ckpt = os.path.join(src, f"step_{args.step:06d}.pt")
    if not os.path.exists(ckpt):
        saved = sorted(f for f in os.listdir(src) if f.startswith("step_")) if os.path.isdir(src) else []
        print(f"branch: {ckpt} does not exist (saved: {', '.join(saved) or 'none'})", file=sys.stderr)
        return 1
    if os.path.exists(os.path.join(dst, "last.pt")):
        print(f"branch: {dst} already has a last.pt; pick a new run name", file=sys.stderr)
        return 1
    os.makedirs(dst, exist_ok=True)
    shutil.copy(ckpt, os.path.join(dst, "last.pt"))
    shutil.copy(os.path.join(src, "anchors_sizes.json"), os.path.join(dst, "anchors_sizes.json"))
    with open(os.path.join(src, "log.txt")) as f:
        kept = log_up_to(f.readlines(), args.step)
    kept.append(f"# branched from {args.src} at step {args.step} ({os.path.relpath(ckpt, HERE)}): {args.why}\n")
    with open(os.path.join(dst, "log.txt"), "w") as f:
        f.writelines(kept)
    print(f"branch: {args.dst} starts at step {args.step}; resume it with RUN={args.dst} training/train_bg.sh")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
