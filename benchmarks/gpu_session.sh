#!/usr/bin/env bash
# One GPU hold, most important first, every result written to $RES as soon as it is measured: the device
# labeller against native (14), the native backend against bare mujoco.rollout (14), the closed-loop
# benchmark (15), the paper preset built through MJX from a cold cache (14; it is then the dataset of the paper run), the
# cached labeller (14), the paper run, its closed loop on MJX (15) and the Fail-Detect / FIPER baselines (16).
# The ICP figures of issues 13 and 14 were measured on 2026-12-17 (benchmarks/results/gpu_h100_2026-12-17.md)
# and are not rerun here.
#   RES=/tmp/w/res bash benchmarks/gpu_session.sh [TRAIN_BUDGET_S]
RES=${RES:-/tmp/w/res}; mkdir -p "$RES"
stamp() { echo "$(date +%T) $*" >> "$RES/steps.log"; }
stamp "start on $(python3 -c 'import jax; print(jax.devices()[0].device_kind)')"
export PREFAIL_JAX_CACHE=/tmp/w/xla_cold   # an empty persistent cache: the first process compiles cold
timeout 540 python3 benchmarks/bench_label_device.py --n 4096 16384 --out "$RES/label_device.md" \
  > "$RES/label_device.log" 2>&1; stamp "label_device rc $?"
timeout 150 python3 benchmarks/bench_native.py --worlds 128 --threads 1 16 --repeats 2 --json "$RES/native.json" \
  > "$RES/native.md" 2> "$RES/native.log"; stamp "native rc $?"
timeout 150 python3 benchmarks/bench_closed_loop.py --n 1024 4096 --out "$RES/closed_loop_gpu.md" \
  > "$RES/closed_loop_gpu.log" 2>&1; stamp "closed_loop_bench rc $?"
export PREFAIL_JAX_CACHE=/tmp/w/xla_paper  # cold again: the default train.py's dataset step
timeout 240 python3 - > "$RES/paper_build.log" 2>&1 <<'PY'
import time
t0 = time.perf_counter()
from prefail_jax.labeling import LabelConfig, generate_dataset, preset
generate_dataset("data/paper", preset("paper"), LabelConfig(), backend="mjx", progress=False)
print(f"paper preset built through MJX from a cold cache in {time.perf_counter() - t0:.1f} s (process start included)")
PY
stamp "paper_build rc $?"
[ -f data/paper/manifest.json ] || rm -rf data/paper data/paper.partial   # paper_run builds it natively then
PREFAIL_JAX_CACHE=/tmp/w/xla_cold \
timeout 120 python3 benchmarks/bench_label_device.py --n 4096 --skip-native --out "$RES/label_device_cached.md" \
  > "$RES/label_device_cached.log" 2>&1; stamp "label_device_cached rc $?"
OUT="$RES/paper" BASELINES=0 BENCH=0 bash benchmarks/paper_run.sh "${1:-300}" 8; stamp "paper_run rc $?"
timeout 240 python3 evaluate.py --run runs/paper --closed-loop --loop-backend mjx --out "$RES/closed_loop_paper" \
  --no-progress > "$RES/closed_loop_paper.log" 2>&1; stamp "closed_loop_paper rc $?"
timeout 300 python3 evaluate.py --run runs/paper --baselines --out "$RES/baselines" --no-progress \
  > "$RES/baselines.log" 2>&1; stamp "baselines rc $?"
# Issue 12: the CPU ceiling recipe (README experiment log rows 23-25) on the paper preset, same data
# and budget: without the fed-back risk, fewer oversampled risky frames, a target 10 frames ahead.
OUT="$RES/paper_recipe" RUN=runs/paper_recipe BASELINES=0 BENCH=0 \
EXTRA_SET='model.inputs=["images","motion","rel_pose","plan","ee_pos","joint_pos","joint_vel"] train.anticipation=10 train.high_risk_fraction=0.15' \
  bash benchmarks/paper_run.sh "${1:-300}" 8; stamp "paper_recipe rc $?"
stamp done
