#!/bin/sh
# Export the latest checkpoint of run $1 (default r1; env CKPT for another) to models/, fit its score calibration on
# the validation split, evaluate it on N test images ($2,
# default 300) and write models/MODEL_CARD.md (env STATUS, NOTES: the card's status line and notes). Training may keep running meanwhile.
set -e
cd "$(dirname "$0")/.."
RUN=${1:-r1}
N=${2:-300}
export OMP_NUM_THREADS=1 MUJOCO_GL=egl
PY=training/.venv/bin/python
mkdir -p training/runs/$RUN/eval
# CKPT picks another checkpoint of the run (one chosen on the validation split, say); default last.pt
cp "${CKPT:-training/runs/$RUN/last.pt}" training/runs/$RUN/eval/exported.pt
nice -n 10 $PY training/export.py --ckpt training/runs/$RUN/eval/exported.pt 2>/dev/null | tail -1 > training/runs/$RUN/eval/export.json
cat training/runs/$RUN/eval/export.json
# the score calibration of the new file, fitted on the validation split (export wrote anchors.json afresh)
nice -n 10 $PY training/calibrate.py > training/runs/$RUN/eval/calibration.json
# and the one for config iou = "approx" (NMS and voting with IoU* count other voters)
nice -n 10 $PY training/calibrate.py --iou approx > training/runs/$RUN/eval/calibration_approx.json
# records.npz: the per-image records, for compare.py against the previous model's on the same test images
nice -n 10 $PY training/evaluate.py --max-images "$N" --bench --out training/runs/$RUN/eval/eval.json \
  --records training/runs/$RUN/eval/records.npz
# the deployed path's latency (tract, with onnxruntime in the same run) and the SITL-frame check, when the
# release binary exists; pause training first for figures worth quoting
BIN=target/release/aerograsp
EXTRA=""
if [ -x "$BIN" ]; then
  AEROGRASP_PYTHON=.venv/bin/python $BIN bench detect --json --iterations 100 > training/runs/$RUN/eval/tract_bench.json \
    && EXTRA="--tract-bench training/runs/$RUN/eval/tract_bench.json"
  .venv/bin/python sitl/eval_camera_detection.py --frames 60 --json --bin $BIN > training/runs/$RUN/eval/sitl_eval.json \
    && EXTRA="$EXTRA --sitl-eval training/runs/$RUN/eval/sitl_eval.json"
fi
nice -n 10 $PY training/write_card.py --ckpt training/runs/$RUN/eval/exported.pt --eval training/runs/$RUN/eval/eval.json \
  --export-json training/runs/$RUN/eval/export.json --calibration training/runs/$RUN/eval/calibration.json \
  --calibration-approx training/runs/$RUN/eval/calibration_approx.json $EXTRA ${STATUS:+--status "$STATUS"} ${NOTES:+--notes "$NOTES"}
