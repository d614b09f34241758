#!/bin/sh
# Start (or resume) the background training run r1 at the lowest priority.
# THREADS (default 1) sets torch's intra-op threads; nice 19 lets builds and tests go first.
# LR (default 0.01) is the base learning rate from this resume on (a step decay: resume with LR=0.001).
cd "$(dirname "$0")"
THREADS=${THREADS:-1}
LR=${LR:-0.01}
export OMP_NUM_THREADS=$THREADS MKL_NUM_THREADS=$THREADS
mkdir -p runs/r1
exec nice -n 19 .venv/bin/python train.py --run r1 --steps 20000 --threads "$THREADS" --lr "$LR" >> runs/r1/stdout.txt 2>&1
