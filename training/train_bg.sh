#!/bin/sh
# Start (or resume) the background training run r1 at the lowest priority, one thread.
cd "$(dirname "$0")"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
mkdir -p runs/r1
exec nice -n 19 .venv/bin/python train.py --run r1 --steps 20000 --threads 1 >> runs/r1/stdout.txt 2>&1
