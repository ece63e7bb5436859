#!/usr/bin/env bash
# The quality yardstick at paper scale on a GPU machine (issue 12): build the paper preset with C MuJoCo
# on all host threads, extract every feature (relative motion, relative pose, plan, privileged object
# state, images) on the GPU, then run benchmarks/quality.py (physics, sweep monotonicity, ceilings).
# Works under /tmp/w (outside the working tree); tables and logs go to /tmp/w/res as they come.
#   bash benchmarks/paper_quality.sh [EPOCHS] [STEPS_PER_EPOCH]
set -o pipefail
W=/tmp/w; R=$W/res; mkdir -p "$R"
EPOCHS=${1:-5}; STEPS=${2:-400}
start=$(date +%s)
stamp() { echo "[paper_quality] $(( $(date +%s) - start )) s: $*" | tee -a "$R/timeline.txt"; }
stamp "start on $(python3 -c 'import jax; print(jax.devices()[0].device_kind)')"
if [ ! -f $W/paper/manifest.json ]; then
  python3 -m prefail_jax.labeling --preset paper --backend native --out $W/paper 2>&1 \
    | tr "\r" "\n" | grep -v "^ *$" | tail -n 16 >> "$R/timeline.txt"
fi
stamp "dataset ready"
if [ ! -f $W/paper/features/manifest.json ]; then
  python3 -c "from prefail_jax.perception.features import extract_features; extract_features('$W/paper', progress=False)" \
    >> "$R/timeline.txt" 2>&1
fi
stamp "features ready"
python3 benchmarks/quality.py --dataset $W/paper --out $W/q --tables "$R" --sweep-sample 256 \
  --epochs "$EPOCHS" --anticipation 0 3 --no-progress \
  --set train.batch_size=256 train.steps_per_epoch="$STEPS" train.val_trajectories=256 2> "$R/quality.log"
stamp "quality done (rc $?)"
