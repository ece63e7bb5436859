#!/usr/bin/env bash
# Issue 12 (README experiment log row 82): the particle-filter twin (benchmarks/twin_filter.py) on the GPU
# machine's 16 host threads (C MuJoCo), from the samples `twin_filter.py --export` wrote on the CPU machine
# (runs/filter_inputs_96.npz: 96 validation and 96 test trajectories of data/paper, seed 0;
# runs/filter_inputs_288.npz: 288 of each; runs/filter_inputs_all.npz: the whole splits, 578 each). Every step's report lands in $RES as it finishes.
#   known96     mass and COM measured (a wrist force-torque sensor's payload), friction and inertia identified
#   knownerr96  the same with a 5% mass error and COM off by 5% of the half-extent
#   pose96      nothing measured, the orientation seen too (--sigma-deg 2)
#   k64         nothing measured, 64 hypotheses a trajectory (the CPU ran 16)
#   known288    known96 on 288 trajectories of each split
#   knownerr288 knownerr96 with each restart's object and seen place 1.4 mm off (--place-noise 1.4), 288 of each
#   fricsplit   fricjoin in four processes, one a sample's split (--only, then --merge), each on a quarter of the
#               cores; LOOK the frames of plan a restart runs (default 45); SAMPLES="A" the first sample only (two
#               processes, half of the cores each). SAMPLES=B LOOK=60 ran in 790 s on one H200 host (2026-12-25,
#               twin_filter_h200host_2026-12-25b.md: 0.889 / 0.944 / 0.982 against look 45's 0.829 / 0.913 / 0.962)
#   knownall    known96 on the whole splits
#   seen288     known288 restarted with the velocity a robot knows (--velocity seen: the carrier's rigid motion
#               from the arm's joints plus the object's motion on it from two sights a frame apart, place and
#               orientation), the run kept (.npz)
#   robot288    seen288 with knownerr288's errors and a 2-degree tilt error in every sight: what a robot with a
#               payload sensor and the two calibrated cameras can know, the run kept
#   known288s   known288 again with the run kept (which failures does it miss, and why?)
#   own288      seen288 with the state filter (--velocity own): each hypothesis restarted with its own motion on the
#               carrier, simulated from its last restart, not the two sights' difference; the run kept
#   ownrobot288 robot288 with the state filter: what a robot with a payload sensor and the two cameras can know
#   ownrobot288r ownrobot288 scored against labels made on this machine (--relabel: its MuJoCo build does not
#               repeat the CPU machine's labelled rollouts on about 6% of them)
#   ownseat288  ownrobot288r with each seen pose seated on the carrier (--seat: a tilt error no longer sinks a resting
#               object into the panel)
#   ownbest288  ownrobot288r with each hypothesis's own pose moved a tenth of the way to the seen one (--pose-gain 0.1)
#               and its own draw of the measured mass and COM (--spread-known): the best robot-knowable filter on the
#               CPU samples (log row 86)
#   exactbeta288 the state filter with exact sights and payload and each hypothesis's motion corrected by half the
#               seen pose's difference from its prediction per stride (--velocity-gain 0.5; log row 87: 0.905 / 1.000
#               and 0.956 / 0.872 on the CPU's two 96 + 96 samples), against this machine's labels
#   ownbeta288  ownbest288 with a velocity gain of 0.3 (log row 87: within the noise on the CPU samples)
#   lift288     ownbeta288 with the height and tilt each hypothesis's own (--lift-gain 0: the sights move only the place
#               on the panel and the heading, the contact stays the simulated one; log row 89)
#   fric288     lift288 with the friction measured too, 5% off (--known friction --friction-error 0.05: a tilt test
#               before the motion; log row 90)
#   fric288s1, lift288s1  the two with seed 1's draws (errors, prior, resamplings)
#   fricjoin    fric288 on the two disjoint samples at once (filter_inputs_288.npz and _288b.npz: 576 of each split's
#               578), each on half of the cores, joined (twin_filter.py --compare a+b); SEED the world's seed (sights,
#               readings), FSEED the filter's (default SEED's): one robot's ensemble is one SEED's runs of several FSEEDs
# known96 and knownerr96 ran on the CPU (2026-12-24, 940-960 s each on 2 cores; about 170 s expected on 16 threads,
# 3x that for the 288 samples: 380 s each on one H200 host the same day; ownrobot288 took 740 s there, its outcomes
# differing from the labels on 36 of 576 rollouts: that host's MuJoCo build); fric288 and lift288 ran on an H100 host
# (721 s and 554 s; twin_filter_h100host_2026-12-24f.md: +0.050 pooled for the friction reading, against -0.010 on
# the CPU's samples); the default runs them again with seed 1's draws first (fric288s1, lift288s1: is +0.050 the
# reading's or the draw's? Row 91 answered it on the CPU, against its own labels: +0.025 and
# +0.034 pooled for seeds 1 and 0), then the velocity gain with exact sights and with every error
# (both ran: twin_filter_h200host_2026-12-24e.md), then the older robot-knowable steps and the exact-sight ones; at
# 625-980 s a 288-trajectory step, one or two fit in one session's 30 minutes of device time (ownrobot288 and
# ownseat288 ran 2026-12-24; ownbest288 in 625 s the session after, when the machine's start took 350 s of device
# time); exactbeta288 and ownbeta288 in 717 s and 664 s the session after that (results
# twin_filter_h200host_2026-12-24e.md).
#   RES=/tmp/w/res STEPS="known288 k64" bash benchmarks/gpu_filter.sh
RES=${RES:-/tmp/w/res}; mkdir -p "$RES"
step() {
  local name=$1; shift
  local t0; t0=$(date +%s)
  python3 benchmarks/twin_filter.py "$@" --out "$RES/$name.md" >> "$RES/steps.log" 2>&1
  echo "$name: rc $? in $(( $(date +%s) - t0 )) s (twin_filter.py $*)" >> "$RES/times.log"
}
# lift288's filter (row 89's every-error filter with the contact kept), shared by its variants: the payload 5% off, the
# places 1.4 mm, the tilts 2 degrees, against this machine's labels
lift="--inputs runs/filter_inputs_288.npz --particles 16 --known-error 0.05 --place-noise 1.4 --tilt-noise 2 --velocity own
 --pose-gain 0.1 --lift-gain 0 --spread-known --velocity-gain 0.3 --relabel"
# fric288's: the friction read too, 5% off (a tilt test); fricb: the same on the second sample (filter_inputs_288b.npz)
fric="$lift --known mass com friction --friction-error 0.05"; fricb=${fric/filter_inputs_288.npz/filter_inputs_288b.npz}
for s in ${STEPS:-fric288s1 lift288s1 fric288 lift288 exactbeta288 ownbeta288 ownrobot288r own288 robot288 seen288 known288s}; do
  case $s in
    known96) step known96 --inputs runs/filter_inputs_96.npz --particles 16 --known mass com ;;
    knownerr96) step knownerr96 --inputs runs/filter_inputs_96.npz --particles 16 --known mass com --known-error 0.05 ;;
    pose96) step pose96 --inputs runs/filter_inputs_96.npz --particles 16 --sigma-deg 2 ;;
    k64) step k64 --inputs runs/filter_inputs_96.npz --particles 64 ;;
    known288) step known288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com ;;
    knownerr288) step knownerr288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --known-error 0.05 \
      --place-noise 1.4 ;;
    seen288) step seen288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --velocity seen \
      --save "$RES/seen288.npz" ;;
    robot288) step robot288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --known-error 0.05 \
      --place-noise 1.4 --tilt-noise 2 --velocity seen --save "$RES/robot288.npz" ;;
    known288s) step known288s --inputs runs/filter_inputs_288.npz --particles 16 --known mass com \
      --save "$RES/known288s.npz" ;;
    own288) step own288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --velocity own \
      --save "$RES/own288.npz" ;;
    ownrobot288) step ownrobot288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --known-error 0.05 \
      --place-noise 1.4 --tilt-noise 2 --velocity own --save "$RES/ownrobot288.npz" ;;
    ownrobot288r) step ownrobot288r --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --known-error 0.05 \
      --place-noise 1.4 --tilt-noise 2 --velocity own --relabel --save "$RES/ownrobot288r.npz" ;;
    ownseat288) step ownseat288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --known-error 0.05 \
      --place-noise 1.4 --tilt-noise 2 --velocity own --seat --relabel --save "$RES/ownseat288.npz" ;;
    ownbest288) step ownbest288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --known-error 0.05 \
      --place-noise 1.4 --tilt-noise 2 --velocity own --pose-gain 0.1 --spread-known --relabel --save "$RES/ownbest288.npz" ;;
    ownbeta288) step ownbeta288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --known-error 0.05 \
      --place-noise 1.4 --tilt-noise 2 --velocity own --pose-gain 0.1 --spread-known --velocity-gain 0.3 --relabel \
      --save "$RES/ownbeta288.npz" ;;
    lift288) step lift288 $lift --known mass com --save "$RES/lift288.npz" ;;
    fric288) step fric288 $fric --save "$RES/fric288.npz" ;;
    fric288s1) step fric288s1 $fric --seed 1 --save "$RES/fric288s1.npz" ;;
    lift288s1) step lift288s1 $lift --known mass com --seed 1 --save "$RES/lift288s1.npz" ;;
    exactbeta288) step exactbeta288 --inputs runs/filter_inputs_288.npz --particles 16 --known mass com --velocity own \
      --velocity-gain 0.5 --relabel --save "$RES/exactbeta288.npz" ;;
    fricjoin) # fric288 on both disjoint samples at once (a: filter_inputs_288.npz; b: filter_inputs_288b.npz, the
      # --export --skip of a: together 576 of each split's 578), each process pinned to half of the cores (the filter's
      # host-side numpy is serial), seed $SEED (default 0), then the two joined as one run (--compare a+b)
      half=$(( $(nproc) / 2 )); sd=${SEED:-0}; fs=${FSEED:-$sd}; tag=$sd${FSEED:+f$FSEED}
      ( taskset -cp 0-$(( half - 1 )) $BASHPID > /dev/null; step fricA$tag $fric --seed "$sd" --filter-seed "$fs" \
        --save "$RES/fricA$tag.npz" ) &
      ( taskset -cp $half-$(( 2 * half - 1 )) $BASHPID > /dev/null; step fricB$tag $fricb --seed "$sd" \
        --filter-seed "$fs" --save "$RES/fricB$tag.npz" ) &
      wait
      python3 benchmarks/twin_filter.py --compare "$RES/fricA$tag.npz+$RES/fricB$tag.npz" > "$RES/fricjoin$tag.md" 2>&1 ;;
    fricsplit) # fricjoin with each sample's two splits in processes of their own (--only, then --merge): four
      # processes, each pinned to a quarter of the cores; LOOK frames of plan a restart (default 45), SIGHTS the
      # sights that weigh a restart (--sights, default 1), SIGMA the likelihood's mm (--sigma-mm, default 2); TASK
      # the exports' suffix (_it20: filter_inputs_288_it20.npz and _288b_it20.npz, `--same-as` exports of another
      # labelling of the same scenarios); LABELS=export scores against the export's labels (no --relabel: the
      # sights come from this machine's rollouts, which may not repeat the labelled ones)
      samples=${SAMPLES:-A B}; set -- $samples; q=$(( $(nproc) / (2 * $#) )); [ $q -ge 1 ] || q=1
      sd=${SEED:-0}; fs=${FSEED:-$sd}; lk=${LOOK:-45}; i=0
      tag=$sd${FSEED:+f$FSEED}l$lk${SIGHTS:+s$SIGHTS}${SIGMA:+m$SIGMA}${TASK:-}${LABELS:+L$LABELS}
      for ab in $samples; do
        inp=$fric; [ $ab = B ] && inp=$fricb
        inp=${inp/filter_inputs_288.npz/filter_inputs_288${TASK:-}.npz}; inp=${inp/_288b.npz/_288b${TASK:-}.npz}
        [ "${LABELS:-}" = export ] && inp=${inp/ --relabel/}
        for sp in val test; do
          ( taskset -cp $(( i * q ))-$(( i * q + q - 1 )) $BASHPID > /dev/null; step fric$ab$tag$sp $inp --seed "$sd" \
            --filter-seed "$fs" --look "$lk" --sights "${SIGHTS:-1}" --sigma-mm "${SIGMA:-2}" --only $sp \
            --save "$RES/fric$ab$tag$sp.npz" ) &
          i=$(( i + 1 ))
        done
      done
      wait
      joined=""
      for ab in $samples; do
        python3 benchmarks/twin_filter.py --merge "$RES/fric$ab$tag.npz" "$RES/fric$ab${tag}val.npz" "$RES/fric$ab${tag}test.npz"
        joined=$joined${joined:++}$RES/fric$ab$tag.npz
      done
      python3 benchmarks/twin_filter.py --compare "$joined" --look "$lk" > "$RES/fricsplit$tag.md" 2>&1 ;;
    knownall) step knownall --inputs runs/filter_inputs_all.npz --particles 16 --known mass com ;;
    *) echo "unknown step $s" >> "$RES/times.log" ;;
  esac
done
