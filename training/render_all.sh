#!/bin/sh
# Render the whole data set in the background order training wants it (resumable: done shards are skipped).
cd "$(dirname "$0")"
export MUJOCO_GL=egl LP_NUM_THREADS=1 OMP_NUM_THREADS=1
PY=.venv/bin/python
$PY gen_data.py --split train --first 0 --shards 4
$PY gen_data.py --split test --first 0 --shards 10
$PY gen_data.py --split train --first 4 --shards 76
