#!/usr/bin/env bash
# Train GoMVS on synthetic scenes on ONE GPU (H100 class) in under 10 minutes, from nothing:
# scenes are rendered on the fly by the CPU workers, so no dataset is needed.
#
#   bash benchmarks/train_gpu.sh [OUT_DIR]          (default runs/synth_gpu)
#
# Writes OUT/last.ckpt (resumable, official {"model": ...} format), OUT/model_XXXXXXX.ckpt,
# OUT/train_record.json (command, data, steps, hardware, time, final and validation losses),
# OUT/gomvs_synth.pth (model-only, ~6 MB, for `gomvs depth --weights`) and OUT/bench.txt / bench.json
# (depth on fresh synthetic scenes, checkpoint vs the training-free method).
#
# Budget: training stops cleanly at TRAIN_MIN minutes (default 8.5) whatever --steps says, then
# validates and writes the checkpoint and record; the benchmark afterwards is extra.
# Knobs (environment): STEPS (2400), BATCH (4), SIZE (320x256), VIEWS (5), WORKERS (nproc-2),
# PRECISION (bf16), TRAIN_MIN (8.5), BENCH_SCENES (6; 0 = skip the benchmark), DEVICE (cuda; `cpu` only
# for a dry run of this script, e.g. DEVICE=cpu SIZE=64x64 STEPS=2 BENCH_SCENES=1 EXTRA="--ndepths 8,4,2").
set -euo pipefail
cd "$(dirname "$0")/.."

OUT=${1:-runs/synth_gpu}
STEPS=${STEPS:-2400}
BATCH=${BATCH:-4}
SIZE=${SIZE:-320x256}
VIEWS=${VIEWS:-5}
PRECISION=${PRECISION:-bf16}
TRAIN_MIN=${TRAIN_MIN:-8.5}
BENCH_SCENES=${BENCH_SCENES:-6}
DEVICE=${DEVICE:-cuda}
EXTRA=${EXTRA:-}
NPROC=$(nproc)
WORKERS=${WORKERS:-$(( NPROC > 3 ? NPROC - 2 : 1 ))}

DEVICE="$DEVICE" python - <<'PY'
import os, sys, torch
if os.environ["DEVICE"] == "cpu":
    print("dry run on CPU"); sys.exit(0)
if not torch.cuda.is_available():
    sys.exit("train_gpu.sh: no CUDA device visible (this script is for a GPU machine)")
print("GPU:", torch.cuda.get_device_name(0), "| torch", torch.__version__)
PY

# Each loader worker renders scenes with one thread; the main process drives the GPU.
export OMP_NUM_THREADS=1

start=$(date +%s)
train() {  # $1 = precision, $2 = minutes
  # shellcheck disable=SC2086
  gomvs train --data synthetic --out "$OUT" --device "$DEVICE" --precision "$1" $EXTRA \
    --size "$SIZE" --views "$VIEWS" --batch-size "$BATCH" --steps "$STEPS" \
    --time-limit "$2" --workers "$WORKERS" \
    --val-every 500 --val-samples 16 --save-every 500 --keep 2 --log-every 50 --seed 1
}
if ! train "$PRECISION" "$TRAIN_MIN"; then
  # Mixed precision is the one path no CPU test covers: fall back to fp32 for the time that is left.
  left=$(python -c "print(max(1.0, $TRAIN_MIN - ($(date +%s) - $start) / 60))")
  echo "training with $PRECISION failed; retrying in fp32 for $left min"
  train fp32 "$left"
fi
echo "training wall time: $(( $(date +%s) - start )) s"

python -m pipelines.train.export "$OUT/last.ckpt" "$OUT/gomvs_synth.pth"

if [ "$BENCH_SCENES" -gt 0 ]; then
  python benchmarks/bench_train.py --weights "$OUT/gomvs_synth.pth" --scenes "$BENCH_SCENES" \
    --size "$SIZE" --views "$VIEWS" --device "$DEVICE" --json "$OUT/bench.json" | tee "$OUT/bench.txt"
fi
echo "total wall time: $(( $(date +%s) - start )) s -> $OUT"
