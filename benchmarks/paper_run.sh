#!/usr/bin/env bash
# Paper-scale run on a GPU machine: build the paper preset (C MuJoCo on all host threads), extract
# features on the GPU, train with a wall-time budget, evaluate on the test split, then the perception
# benchmarks. Results (report, metrics, plots, logs) are copied to $OUT (default: runs/paper_out).
#   bash benchmarks/paper_run.sh [SCRIPT_SECONDS_BEFORE_EVALUATION] [EPOCHS]
#   BASELINES=1 bash benchmarks/paper_run.sh 360 8      # and the Fail-Detect / FIPER table after it
#   BENCH=0 ...                                          # without the perception benchmarks at the end
#   RUN=runs/paper_b EXTRA_SET="train.anticipation=10" ...  # another run on the same data, more overrides
#   DATA=data/paper_sweep RUN=runs/paper_sweep ...           # another dataset directory (default data/paper)
#   TWIN=1 ...                                               # and train.py's twin stage (about 27 min on 16 cores)
# Training gets whatever is left of SCRIPT_SECONDS_BEFORE_EVALUATION (default 360) after the dataset
# and features, at least 60 s; TRAIN_S=300 fixes it instead (A/B runs whose steps find the data built or not).
# The script exits with train.py's status.
set -o pipefail
OUT=${OUT:-runs/paper_out}
DATA=${DATA:-data/paper}
mkdir -p "$OUT"
BUDGET_S=${1:-360}
EPOCHS=${2:-8}
start=$(date +%s)
stamp() { echo "[paper_run] $(( $(date +%s) - start )) s: $*" | tee -a "$OUT/timeline.txt"; }
stamp "start on $(python -c 'import jax; print(jax.devices()[0].device_kind)')"
if [ ! -f "$DATA/manifest.json" ]; then
  python -m prefail_jax.labeling --preset paper --backend native --out "$DATA" 2>&1 \
    | tr "\r" "\n" | grep -v "^ *$" | tail -n 3 >> "$OUT/timeline.txt"
fi
stamp "dataset ready: $(python -c 'import json, sys; print(json.load(open(sys.argv[1]))["counts"])' "$DATA/manifest.json")"
if [ ! -f "$DATA/features/manifest.json" ]; then
  python -c 'import sys; from prefail_jax.perception.features import extract_features; extract_features(sys.argv[1], progress=False)' "$DATA" \
    >> "$OUT/timeline.txt" 2>&1
fi
stamp "features ready"
if [ -z "${TRAIN_S:-}" ]; then
  TRAIN_S=$(( BUDGET_S - ($(date +%s) - start) ))
  [ "$TRAIN_S" -lt 60 ] && TRAIN_S=60
fi
RUN=${RUN:-runs/paper}
# Validation on the whole split (train.py's default): 192 trajectories picked worse epochs (experiment log row 67).
# shellcheck disable=SC2086  # EXTRA_SET: whitespace-separated overrides
TWIN_FLAG=--no-twin; [ "${TWIN:-0}" = 1 ] && TWIN_FLAG=--twin  # the twin's stage outlasts a hold's budget
python train.py --dataset "$DATA" --run "$RUN" --epochs "$EPOCHS" --no-progress "$TWIN_FLAG" \
  --set train.batch_size=256 train.steps_per_epoch=500 \
        "train.time_limit_s=$TRAIN_S" ${EXTRA_SET:-} > "$OUT/train.log" 2>&1
train_rc=$?
stamp "trained and evaluated (rc $train_rc, $TRAIN_S s of training)"
cp "$RUN"/report.md "$RUN"/metrics.json "$RUN"/risk_curves.png "$RUN"/threshold_sweep.png "$OUT/" 2>/dev/null
if [ "${BASELINES:-0}" = 1 ]; then  # issue 16: Fail-Detect and FIPER beside this run (ResNet-18 policy)
  python evaluate.py --run "$RUN" --baselines --out "$OUT/baselines" --no-progress > "$OUT/baselines.log" 2>&1
  stamp "baselines (rc $?)"
fi
if [ "${BENCH:-1}" = 1 ]; then  # BENCH=0: no perception benchmarks after the run
timeout 45 python benchmarks/bench_icp.py --points 64 128 --batch 1000 100000 --kdtree-max 1000 \
  > "$OUT/bench.md" 2>/dev/null
timeout 25 python benchmarks/bench_render.py --batch 16 128 >> "$OUT/bench.md" 2>/dev/null
timeout 45 python benchmarks/bench_train.py --batch 256 --dataset "$DATA" >> "$OUT/bench.md" 2>/dev/null
fi
stamp "done"
exit "$train_rc"
