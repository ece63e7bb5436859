#!/usr/bin/env bash
# The GPU figures of issues 13 (ICP iterations), 14 (labelling on the accelerator) and 15 (closed loop on
# MJX), most important first, each written to $RES as soon as it is measured. Run from the project root on the GPU host:
#   RES=/tmp/w/res bash benchmarks/gpu_labelling.sh
RES=${RES:-/tmp/w/res}; mkdir -p "$RES"
stamp() { echo "$(date +%T) $*" >> "$RES/steps.log"; }
export PREFAIL_JAX_CACHE=/tmp/w/xla_cold   # an empty persistent cache: the first process compiles cold
stamp label_device
python3 benchmarks/bench_label_device.py --n 4096 16384 --out "$RES/label_device.md" > "$RES/label_device.log" 2>&1
stamp icp
python3 benchmarks/bench_icp.py --points 64 --batch 1000 100000 --json "$RES/icp_gpu.json" \
  > "$RES/icp_gpu.md" 2> "$RES/icp_gpu.log"
stamp closed_loop
python3 benchmarks/bench_closed_loop.py --n 1024 4096 --out "$RES/closed_loop_gpu.md" > "$RES/closed_loop_gpu.log" 2>&1
stamp label_device_cached
python3 benchmarks/bench_label_device.py --n 4096 --skip-native --out "$RES/label_device_cached.md" \
  > "$RES/label_device_cached.log" 2>&1
stamp paper_build
export PREFAIL_JAX_CACHE=/tmp/w/xla_paper  # cold again: train.py --preset paper --backend mjx's dataset step (issue 14; the default's until 2026-12-25)
python3 - > "$RES/paper_build.log" 2>&1 <<'PY'
import time
t0 = time.perf_counter()
from prefail_jax.labeling import LabelConfig, generate_dataset, preset
generate_dataset("/tmp/w/paper", preset("paper"), LabelConfig(), backend="mjx")
print(f"paper preset built through MJX from a cold cache in {time.perf_counter() - t0:.1f} s (process start included)")
PY
stamp done
