#!/usr/bin/env bash
# One GPU hold, most important first, every result written to $RES as soon as it is measured. The steps:
#   together       two buckets' frames in one program against one after another (profile_step.py --together;
#                  14: the tick is latency-bound, 2026-12-23; one scan of two buckets 1.09x the two alone, 2026-12-23b)
#   paper_recipe   one paper run of the accelerator default (train.py's DEFAULTS; issue 12, README experiment log
#                  rows 45-65), its dataset built natively on 16 threads
#   sweep_ab       paper_recipe, then the same scenarios labelled by the sweep and trained on, each run scored
#                  against both label sets (issue 12: t_stop as the latest safe frame)
#   paper_noimages the same run without the images, on the same data (issue 12, row 75: 0.636 against 0.648 with
#                  them, seed 0, 2026-12-22)
#   closed_loop    its closed loop on MJX (15)
#   closed_bench   the closed-loop benchmark at 4,096 worlds (15)
#   schedule_labels  the device labeller at 16,384 with LHS graph scheduling cold, from its cache, with CONCURRENT, and
#                  LHS cold again, labels against the first (14; 2026-12-23c: CONCURRENT made the default)
#   mixed_schedule the one-loop labeller (label.mixed) under both graph schedules, labels against schedule_labels' (14;
#                  2026-12-23c: 235/s with CONCURRENT, no gain)
#   label_device   the device labeller against native at 16,384 in one process (issue 14)
#   label_exit     label_device's native and default rows and rollout_exit's full-rollout row in one process (14)
#   label_concurrent  the buckets' loops launched at once (the default) against one after another (14)
#   label_autotune the device labeller compiled without XLA's GPU autotuning, cold (14: compile time)
#   autotune_repro two cold compiles without autotuning, the second's labels against the first's (14: a GPU
#                  dataset reproducible without the same compilation cache?)
#   label_warp     the device labeller on MuJoCo Warp through MJX beside MJX-JAX and native (14; needs warp-lang)
#   rollout_exit   the device labeller at 16,384 with full-length nominal rollouts beside the default (rollouts end
#                  at the fall or at rest: 40% of rollout frames on the CPU; 14; after label_device: its cache)
#   label_lanes    the per-bucket labeller on fewer lanes than a bucket's scenarios (LANES_PB, default "2048 1024"):
#                  rollouts queue and keep the lanes busy once the rollout exit frees them (14)
#   label_mixed    every bucket in one loop on one MJX model (label.mixed), beside the default and native (14)
#   mixed_lanes    the one-loop labeller at other lane counts (LANES, default 8192, at most the worlds; 14)
#   xla_graphs     one bucket's device labeller under three XLA command-buffer (CUDA graph) settings (14)
#   unroll         one bucket's device labeller at 1, 6 and 17 substeps a scan iteration (UNROLLS; 14)
#   solver_levers  fewer Newton iterations: the labels they change and the MJX time they save (14)
#   label_caps     the device labeller with the solver converged (Newton / line-search caps 20/20, log row 90: 2.2% of
#                  the test outcomes rounding decides against 5.7%; CAPS_ROWS for others, e.g. 10/10), beside the
#                  default and native at 16,384 in one process: what a converged default costs (12, 14)
#   label_cached   the device labeller from the warm persistent cache (14; after label_device in the same hold)
#   label_depth    the device labeller at 1 and 3 levels of the bisection tree a round (DEPTHS; default 2; 14)
#   label_kary     the device labeller with K-ary rounds (K = 3): more lanes busy, fewer rounds (14; 2026-12-21's
#                  bisection kept a third of its lanes busy); compare with label_device's native row
#   paper_build    the paper preset built through MJX from a cold cache (14), into data/paper_mjx (removed after)
#   paper_build_mixed  the same with every bucket in one loop (label.mixed; 14)
#   baselines      the Fail-Detect / FIPER baselines beside it (16)
#   native         the native backend against bare mujoco.rollout (14)
# Measured so far: the ICP figures and the 1,024-world closed loop on 2026-12-17
# (benchmarks/results/gpu_h100_2026-12-17.md); the paper run, the baselines, the device labeller cold, the MJX
# paper build and the native table on 2026-12-21 (gpu_h200_2026-12-21.md); the paper run again, three rows of the
# MJX closed loop at paper scale and the 4,096-world closed-loop benchmark on 2026-12-22 (gpu_h200_2026-12-22.md);
# the device labeller with and without the rest exit and at 2 and 3 levels a round, the MJX paper build (112 s)
# and the A/B without images, later on 2026-12-22 (gpu_h200_2026-12-22b.md); the one-loop labeller (label.mixed),
# the K-ary and warm-cache labellers, XLA's command buffers and the scan unroll on an H100, later still
# (gpu_h100_2026-12-22c.md); the rollout exit's rate, the paper builds with it (per bucket and in one loop), 2,048
# lanes a bucket, the solver's iteration caps, the warm cache and the buckets' loops at once for two and three
# buckets on an H100 (gpu_h100_2026-12-22d.md); MuJoCo Warp through MJX (5.7x slower than MJX-JAX there), the
# six buckets' loops at once (no gain), compiles without autotuning (no gain) and the paper build (166 s) on an
# H100 (gpu_h100_2026-12-22e.md); an MJX step stage by stage and a substep against the worlds on an H100
# (gpu_h100_2026-12-23.md: latency-bound); two buckets' substeps in one scan, no gain, and XLA's CONCURRENT graph scheduling (a substep 0.80x, the device
# labeller 1.18x; gpu_h100_2026-12-23b.md); its labels against run-to-run and compile-to-compile differences (made the
# default) and the one-loop labeller with it (gpu_h100_2026-12-23c.md). The CONCURRENT default's paper build (102.5 s) and labeller
# against native (445 against 213/s) on an H200 (gpu_h200_2026-12-23d.md). Still missing: the whole MJX closed-loop table (15, resolved).
# The paper run's best validation came at 1-2 k steps (row 65), so 6 epochs of 512 steps are enough for it.
#   RES=/tmp/w/res bash benchmarks/gpu_session.sh [SECONDS_BEFORE_EVALUATION]   # EPOCHS=20 for the paper run
#   STEPS="paper_recipe label_device baselines" bash benchmarks/gpu_session.sh 270   # a short hold
RES=${RES:-/tmp/w/res}; mkdir -p "$RES"
RUN=runs/paper_recipe
TRAIN_BUDGET=${1:-330}
stamp() { echo "$(date +%T) $*" >> "$RES/steps.log"; }

bench_device() {  # NAME CACHE SECONDS ARGS...: bench_label_device.py ARGS from the compilation cache /tmp/w/CACHE, at most
  # SECONDS, its table in $RES/NAME.md and its output in $RES/NAME.log
  local name=$1 cache=$2 seconds=$3
  shift 3
  PREFAIL_JAX_CACHE="/tmp/w/$cache" timeout "$seconds" python3 benchmarks/bench_label_device.py "$@" --out "$RES/$name.md" \
    > "$RES/$name.log" 2>&1
}
together() {  # buckets' frames (2,752 worlds each, 16,384's bucket lanes) in one program, each with its own model,
  # against each alone (14). 2026-12-23b (H100): box + cylinder in one scan 1.09x the two alone (no shared floor);
  # all six families did not compile and run within 540 s
  timeout 420 python3 benchmarks/profile_step.py --together --worlds 2752 --families box cylinder --reps 10 \
    --out "$RES/together.md" > "$RES/together.log" 2>&1
}
schedule_labels() {  # (14) labels of XLA's graph schedules, each run its own process: LHS cold, LHS from that cache
  # (run-to-run), CONCURRENT (the default since 2026-12-23c) cold, LHS cold again (compile-to-compile). 2026-12-23c: the
  # cached program repeats its labels exactly; two cold LHS compiles differ as much as CONCURRENT and LHS (2.1 / 2.3%)
  local rc=0
  bench_device schedule_lhs1 xla_sl 300 --n 16384 --skip-native --graph-schedule lhs --save-labels "$RES/labels_lhs1.npz" || return $?
  bench_device schedule_lhs2 xla_sl 240 --n 16384 --skip-native --graph-schedule lhs --compare-labels "$RES/labels_lhs1.npz" \
    || rc=$?
  bench_device schedule_concurrent xla_sl 300 --n 16384 --skip-native --graph-schedule concurrent \
    --compare-labels "$RES/labels_lhs1.npz" || rc=$?
  bench_device schedule_lhs_cold2 xla_sl_cold2 300 --n 16384 --skip-native --graph-schedule lhs \
    --compare-labels "$RES/labels_lhs1.npz" || rc=$?
  return $rc
}
mixed_schedule() {  # (14) the one-loop labeller (label.mixed) collides every family's geom in every world: six
  # independent collision kernels a substep, which CONCURRENT graph scheduling may run side by side. Both schedules,
  # each from its own cold cache, the labels against schedule_labels' first LHS run
  local s rc=0
  for s in lhs concurrent; do
    bench_device mixed_$s xla_ms_$s 240 --n 16384 --skip-native --mixed --mixed-lanes 16384 --graph-schedule "$s" \
      --compare-labels "$RES/labels_lhs1.npz" || rc=$?
  done
  return $rc
}
label_device() {  # issue 14's ratio: native on 16 threads and the device default (CONCURRENT since 2026-12-23c) in one
  # process, cold cache (add --compare-rest for a row without the rest exit: 2026-12-22, 273 / 261 per s)
  bench_device label_device xla_cold 540 --n 16384
}
paper_build() {  # cold again: train.py --preset paper --backend mjx's dataset step (issue 14; the default's until 2026-12-25)
  PREFAIL_JAX_CACHE=/tmp/w/xla_paper timeout 300 python3 - > "$RES/paper_build.log" 2>&1 <<'PY'
import time
t0 = time.perf_counter()
from prefail_jax.labeling import LabelConfig, generate_dataset, preset
generate_dataset("data/paper_mjx", preset("paper"), LabelConfig(), backend="mjx", progress=False)
print(f"paper preset built through MJX from a cold cache in {time.perf_counter() - t0:.1f} s (process start included)")
PY
  local rc=$?
  rm -rf data/paper_mjx data/paper_mjx.partial
  return $rc
}
paper_build_mixed() {  # the same from a cold cache with every bucket in one loop (label.mixed): one compile of
  # 22 s instead of six, and a shard's 2,048 scenarios on 2,048 lanes instead of six loops of ~350 (14)
  PREFAIL_JAX_CACHE=/tmp/w/xla_paper_mixed timeout 300 python3 - > "$RES/paper_build_mixed.log" 2>&1 <<'PY'
import time
t0 = time.perf_counter()
from prefail_jax.labeling import LabelConfig, generate_dataset, preset
generate_dataset("data/paper_mjx", preset("paper"), LabelConfig(mixed=True), backend="mjx", progress=False)
print(f"paper preset built through MJX, all buckets in one loop, from a cold cache in {time.perf_counter() - t0:.1f} s")
PY
  local rc=$?
  rm -rf data/paper_mjx data/paper_mjx.partial
  return $rc
}
paper_recipe() {  # no EXTRA_SET: train.py's accelerator default is the recipe
  OUT="$RES/paper_recipe" RUN=$RUN BASELINES=0 BENCH=0 bash benchmarks/paper_run.sh "$TRAIN_BUDGET" "${EPOCHS:-6}"
}
sweep_ab() {  # (12) t_stop by the sweep (the latest safe frame) against bisection's at paper scale: paper_recipe's
  # run, then the same scenarios labelled by the sweep (native, 16 threads; the same nominal rollouts, so the same
  # features), the same recipe trained on them, and each run scored against the other's labels too (CPU medium,
  # log rows 14-15: +0.03 scoring, +0.035 training and scoring; paper scale without images on the CPU, row 77: +0.013
  # scoring, +0.027 both, three seeds). Not yet run on a GPU (the recipe with images)
  paper_recipe || return $?
  local t0=$(date +%s)
  python3 -m prefail_jax.labeling --preset paper --backend native --strategy sweep --out data/paper_sweep 2>&1 \
    | tr "\r" "\n" | grep -v "^ *$" | tail -n 3 > "$RES/sweep_build.log"
  [ -f data/paper_sweep/manifest.json ] || return 1
  stamp "sweep labels in $(( $(date +%s) - t0 )) s"
  python3 benchmarks/bit_identity.py data/paper data/paper_sweep > "$RES/sweep_identity.log" 2>&1
  ln -s "$PWD/data/paper/features" data/paper_sweep/features
  DATA=data/paper_sweep OUT="$RES/paper_sweep" RUN=runs/paper_sweep BASELINES=0 BENCH=0 \
    bash benchmarks/paper_run.sh "$TRAIN_BUDGET" "${EPOCHS:-6}" || return $?
  python3 evaluate.py --run $RUN --dataset data/paper_sweep --out "$RES/bisection_on_sweep" --no-progress \
    > "$RES/bisection_on_sweep.log" 2>&1
  python3 evaluate.py --run runs/paper_sweep --dataset data/paper --out "$RES/sweep_on_bisection" --no-progress \
    > "$RES/sweep_on_bisection.log" 2>&1
}
paper_noimages() {  # the accelerator default's inputs less "images"; the dataset and features are paper_recipe's
  local inputs
  inputs=$(python3 -c 'import json, train; from prefail_jax.model.config import RunConfig
names = RunConfig().with_overrides(train.DEFAULTS["accelerator"]["set"]).model.inputs
print(json.dumps([n for n in names if n != "images"], separators=(",", ":")))')
  OUT="$RES/paper_noimages" RUN=runs/paper_noimages EXTRA_SET="model.inputs=$inputs" BASELINES=0 BENCH=0 \
    bash benchmarks/paper_run.sh "$TRAIN_BUDGET" "${EPOCHS:-6}"
}
baselines() {
  timeout 300 python3 evaluate.py --run $RUN --baselines --out "$RES/baselines" --no-progress > "$RES/baselines.log" 2>&1
}
closed_loop() {  # 2026-12-22: 3 rows in 540 s, then the 8-loop uniform bisection (now a 2-loop grid); rows land in closed_loop_rows.jsonl
  timeout 540 python3 evaluate.py --run $RUN --closed-loop --loop-backend mjx --out "$RES/closed_loop_paper" \
    --no-progress > "$RES/closed_loop_paper.log" 2>&1
}
label_kary() {
  bench_device label_kary xla_cold 300 --n 16384 --skip-native --strategy kary --k 3
}
label_depth() {  # d levels of the bisection tree a round: bisection's labels in ceil(rounds / d) rounds (14); a
  # tick is latency-bound (25 ms at 2,752-4,096 lanes), so fewer rounds pay: 2026-12-22 gave 273 / 328 / 314 per s
  # at 1 / 2 / 3 levels, and 2 became the device default (label_device runs it); DEPTHS="1 3" here, a table each
  local d rc=0
  for d in ${DEPTHS:-1 3}; do
    bench_device label_depth$d xla_cold 240 --n 16384 --skip-native --depth "$d" || rc=$?
  done
  return $rc
}
label_mixed() {  # every bucket in one loop on one MJX model (label.mixed) beside the per-bucket default and native
  bench_device label_mixed xla_mixed 560 --n 16384 --compare-mixed --mixed-lanes "${MIXED_LANES:-16384}"
}
mixed_lanes() {  # the one-loop labeller on other lane counts (LANES), from the warm cache of label_mixed
  local l rc=0
  for l in ${LANES:-8192}; do
    bench_device mixed_lanes$l xla_mixed 200 --n 16384 --skip-native --mixed --mixed-lanes "$l" || rc=$?
  done
  return $rc
}
label_lanes() {  # at most LANES_PB lanes a bucket (the default gives a bucket 1.1x its scenarios, at 16,384 up to
  # 3,264): a tick's cost goes with its lanes, so fewer lanes that stay busy may label faster
  local l rc=0
  for l in ${LANES_PB:-2048 1024}; do
    bench_device label_lanes$l xla_lanes$l 300 --n 16384 --skip-native --lanes "$l" || rc=$?
  done
  return $rc
}
xla_graphs() {  # one bucket's device labeller under XLA's command-buffer (CUDA graph) settings: a tick costs 25 ms at
  # 4,096 lanes whatever they do, a launch-latency cost that graphs of the loop body might cut (14)
  local i=0 flags
  for flags in "" "--xla_gpu_enable_command_buffer=" \
      "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1"; do
    i=$((i + 1))
    echo "XLA_FLAGS='$flags'" > "$RES/xla_graphs$i.log"
    XLA_FLAGS="$flags" PREFAIL_JAX_CACHE=/tmp/w/xla_graphs$i timeout 200 python3 benchmarks/bench_label_device.py --n 4096 \
      --families cylinder --skip-native --out "$RES/xla_graphs$i.md" >> "$RES/xla_graphs$i.log" 2>&1
  done
}
unroll() {  # one bucket's device labeller with 1, 6 and 17 physics substeps a scan iteration (label.unroll; 14)
  local u
  for u in ${UNROLLS:-1 6 17}; do
    bench_device unroll$u xla_unroll 240 --n 4096 --families cylinder --skip-native --unroll "$u"
  done
}
solver_levers() {  # the Newton solver's iteration caps: native labels against the default's, and MJX rollout time
  # ratios of one bucket at 16,384 worlds (14: a cheaper step per world is what 1,000/s needs)
  # CAPS: the Newton / line-search caps compared, the first the reference (default: solver_levers.py's six)
  PREFAIL_JAX_CACHE=/tmp/w/xla_levers timeout 540 python3 benchmarks/solver_levers.py --n 4096 --mjx-worlds 16384 \
    --mjx-families cylinder ${CAPS:+--caps $CAPS} --out "$RES/solver_levers.md" > "$RES/solver_levers.log" 2>&1
}
label_exit() {  # native, the device default (rollouts end at the fall or at rest) and full-length rollouts in one
  # process, cold cache: label_device and rollout_exit in one step, the default labelled once (14)
  bench_device label_exit xla_cold 560 --n 16384 --compare-rollout-exit
}
label_concurrent() {  # every bucket's loop launched one after another (the default) against at once (label.concurrent),
  # the same compiled programs, 16,384 scenarios (14; 2026-12-22d: at once 1.19x for two buckets, 1.12x for three;
  # 2026-12-22e, six buckets: 0.86x at once first, 0.98x with the rows the other way round)
  bench_device label_concurrent xla_cold 400 --n 16384 --skip-native --compare-concurrent
}
label_autotune() {  # the device programs compiled without XLA's GPU autotuning (label.autotune false), cold: the
  # compile time and the rate against label_concurrent's row of the same hold (14: 60-116 s a bucket cold, target 60)
  bench_device label_autotune xla_noautotune 400 --n 16384 --skip-native --no-autotune
}
autotune_repro() {  # (14) do cold compiles repeat their labels without XLA's GPU autotuning? Two cold compiles of
  # the device default with label.autotune false, the second's labels against the first's (2026-12-23c, autotuned:
  # 97.9% of outcomes repeat between two cold compiles, 100% from the same cache)
  bench_device autotune_repro1 xla_na1 300 --n 16384 --skip-native --no-autotune --save-labels "$RES/labels_na1.npz" \
    || return $?
  bench_device autotune_repro2 xla_na2 300 --n 16384 --skip-native --no-autotune --compare-labels "$RES/labels_na1.npz"
}
label_warp() {  # the device labeller on MuJoCo Warp through MJX (physics.mjx_impl=warp) under each of Warp's graph
  # modes (physics.warp_graph: "auto", then WARP_GRAPHS, default "warp_staged warp_staged_ex none"), 4,096 scenarios
  # each (14). 2026-12-22e (H100, `bench_label_device.py --n 16384 --mjx-impl warp`, auto): 62/s against native's
  # 140 and MJX-JAX's 355, 176 ms a tick against 27 (on the CPU 9x MJX-JAX's rate). Needs warp-lang in /tmp/site:
  # benchmarks/warp_parts.sh's parts copied out of the tree (/tmp/warp) one a call while this job runs, then joined
  # and installed (its header); waits WARP_WAIT seconds (default 300) for it while the parts are arriving
  # (/tmp/warp/NAME there), returns at once where none are
  local t0=$(date +%s)
  until python3 -c "import warp" 2> /dev/null; do
    [ -f /tmp/warp/NAME ] || { echo "warp-lang is not installed and no parts in /tmp/warp (benchmarks/warp_parts.sh)" > "$RES/label_warp.log"; return 1; }
    [ $(( $(date +%s) - t0 )) -ge "${WARP_WAIT:-300}" ] && { echo "warp-lang is not installed (benchmarks/warp_parts.sh)" > "$RES/label_warp.log"; return 1; }
    sleep 10
  done
  stamp "warp importable after $(( $(date +%s) - t0 )) s"
  local g
  for g in auto ${WARP_GRAPHS:-warp_staged warp_staged_ex none}; do
    bench_device label_warp_$g xla_warp 240 --n 4096 --mjx-impl warp --warp-graph "$g" --skip-native
    stamp "label_warp $g rc $?"
  done
}
rollout_exit() {  # the default (rollouts end at the fall or at rest) against full-length rollouts; the default's
  # programs from label_device's cache, the other's compiled cold
  bench_device rollout_exit xla_cold 540 --n 16384 --skip-native --compare-rollout-exit
}
label_caps() {  # 2026-12-25 (H100): 20 / 20 125/s against 424; a 10 / 10 row did not fit the 560 s as well (CAPS_ROWS)
  bench_device label_caps xla_caps 560 --n 16384 --compare-caps ${CAPS_ROWS:-20/20}
}
label_cached() {
  bench_device label_device_cached xla_cold 120 --n 16384 --skip-native
}
native() {
  timeout 150 python3 benchmarks/bench_native.py --worlds 128 --threads 1 16 --repeats 2 --json "$RES/native.json" \
    > "$RES/native.md" 2> "$RES/native.log"
}
closed_bench() {  # 2026-12-17 and -21: 4,096 worlds ran past 150 s (two calls and the parts)
  timeout 360 python3 benchmarks/bench_closed_loop.py --n 4096 --out "$RES/closed_loop_gpu.md" \
    > "$RES/closed_loop_gpu.log" 2>&1
}

stamp "start on $(python3 -c 'import jax; print(jax.devices()[0].device_kind)')"
for step in ${STEPS:-sweep_ab autotune_repro label_device}; do  # the next hold: 12 with images, 14 reproducibility
  if ! declare -F "$step" > /dev/null; then stamp "unknown step $step"; continue; fi
  "$step"; stamp "$step rc $?"
done
stamp done
