#!/bin/sh
# Start (or resume) a background training run (RUN, default r1) at the lowest priority.
# HARD_NEG (default 0) weights the hard-negative confidence term (aerograsp_train/loss.py).
# THREADS (default 1) sets torch's intra-op threads; nice 19 lets builds and tests go first.
# CLIP (default 1, SqueezeDet's) clips each parameter's gradient norm; 0 turns it off.
# CONF (default iou, SqueezeDet's) is the positives' confidence target: iou or one.
# MIN_POS (default 1) gives every GT at least that many positive anchors (data.Matcher).
# HEAD (default: the checkpoint's) picks the head design: linear, fine, p8, p8td or p8td64 (a linear checkpoint grows).
# LOW_RANK (e.g. head=96,p8_out=48) factorizes the plain 1x1 output convs (aerograsp_train/lowrank.py); a run keeps its ranks.
# THETA_W (default 1, SqueezeDet's) multiplies the angle term of the box loss.
# STEPS (default 60000) is where it stops; LR (default 0.01) is the base learning rate from this resume on (a step decay: resume with LR=0.001).
cd "$(dirname "$0")"
THREADS=${THREADS:-1}
LR=${LR:-0.01}
STEPS=${STEPS:-60000}
RUN=${RUN:-r1}
HARD_NEG=${HARD_NEG:-0}
CLIP=${CLIP:-1}
CONF=${CONF:-iou}
MIN_POS=${MIN_POS:-1}
THETA_W=${THETA_W:-1}
HEAD_ARG=${HEAD:+--head $HEAD}
LOW_RANK_ARG=${LOW_RANK:+--low-rank $LOW_RANK}
export OMP_NUM_THREADS=$THREADS MKL_NUM_THREADS=$THREADS
mkdir -p runs/$RUN
exec nice -n 19 .venv/bin/python train.py --run "$RUN" --steps "$STEPS" --threads "$THREADS" --lr "$LR" --hard-neg "$HARD_NEG" --clip-norm "$CLIP" --conf-target "$CONF" --min-pos "$MIN_POS" --theta-weight "$THETA_W" $HEAD_ARG $LOW_RANK_ARG >> "runs/$RUN/stdout.txt" 2>&1
