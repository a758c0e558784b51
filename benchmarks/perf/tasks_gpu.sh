#!/usr/bin/env bash
# Pour and push with the cubic servos (issue 29's GPU run), in parts:
#
#   bash benchmarks/perf/tasks_gpu.sh train WORK OUT  # pour: small and default networks, and
#                                                     # small on the demonstrations that come
#                                                     # back higher; pour BC, push from above,
#                                                     # push BC
#   bash benchmarks/perf/tasks_gpu.sh base WORK OUT   # each pour policy's dp/dp_ap on Franka G0
#   bash benchmarks/perf/tasks_gpu.sh pour WORK OUT   # every method, Franka G0/G2/G5, Kuka G5/G6,
#                                                     # with the better pour policy, + figures
#   bash benchmarks/perf/tasks_gpu.sh push WORK OUT   # push from above, Franka G0/G1/G2/G5 and
#                                                     # Kuka G5/G6, + figures
#   bash benchmarks/perf/tasks_gpu.sh all WORK OUT    # train, base, then pour and push side by side
#   bash benchmarks/perf/tasks_gpu.sh rerun WORK OUT  # the shipped policies' case 1, case 3,
#                                                     # push and heatmap sweeps again with cubic
#                                                     # servos: which cells the controller moves
#   bash benchmarks/perf/tasks_gpu.sh pick WORK OUT   # pick-and-place retrained on cubic-servo
#                                                     # demonstrations (diffusion and BC), then
#                                                     # case 1 and case 3 with them, compared
#                                                     # with the shipped sweeps
#   bash benchmarks/perf/tasks_gpu.sh heatmap WORK OUT  # the gripper heatmap with `pick`'s policy
#   bash benchmarks/perf/tasks_gpu.sh noise WORK OUT  # pick-and-place (cubic demonstrations) and
#                                                     # push from above trained with tilt noise
#                                                     # (TILT_NOISE deg, 0.5), then case 1,
#                                                     # case 3 and push from above on both arms
#   bash benchmarks/perf/tasks_gpu.sh last WORK OUT   # what the second run (git 2782b97) left:
#                                                     # pour_default trained beside the heatmap
#                                                     # with the shipped diffusion_cubic, then
#                                                     # pour with every method on the Franka
#                                                     # beside the adapting methods on G2/G5
#                                                     # without the tilt map (tilt_map=false)
#   bash benchmarks/perf/tasks_gpu.sh flip WORK OUT   # for the cubic default: the heatmap and
#                                                     # case 2 with the tilt-noise policy, and
#                                                     # pour with every method on the Franka
#                                                     # (pour_default, the tilt map on)
#   bash benchmarks/perf/tasks_gpu.sh rest WORK OUT   # what the first run (git d796e53) left, and
#                                                     # the pick-and-place policies for the cubic
#                                                     # default: pour_default and pick's two
#                                                     # trained side by side; then pour with every
#                                                     # method, the tilt figures with and without
#                                                     # eq. 2 and pick's cases side by side; last
#                                                     # the heatmap
#
# `all` runs past one call's 10 minutes; start it with benchmarks/perf/detached.sh:
#   bash benchmarks/perf/detached.sh start /tmp/work bash benchmarks/perf/tasks_gpu.sh all /tmp/work /tmp/work/out
#   bash benchmarks/perf/detached.sh wait /tmp/work 530 $OUT      # again, call after call
#
# Every run uses the task options the demonstrations were collected with (their meta.json):
# pour with cubic servos and the pot sideways, push from above (TCP start, 56 steps) with cubic
# servos; pour_return's demonstrations carry the pot back 9 cm up instead of 5 cm
# (`return_height`), so that the way back differs from the way out. WORK keeps the trained runs
# and exports (pour_small, pour_default, pour_return, pour_bc, push, push_bc); OUT gets the
# shippable exports (all but pour_default) as policies.tar.gz (unpack into results/policies/), the
# training logs and the sweeps' CSV/MD/PNG/JSON.
# Sizes shrink for a CPU rehearsal through the environment: STEPS (pour diffusion training
# steps, 18000), PUSH_STEPS (8000), BC_STEPS (20000), BATCH (2048), EPISODES (100 per cell),
# POUR_DATA (results/datasets/pour_g0_cubic), RETURN_DATA (results/datasets/pour_g0_return),
# PUSH_DATA (results/datasets/push_g0_above), PICK_DATA (results/datasets/pick_place_g0_cubic),
# PICK_STEPS (18000), TILT_NOISE (0.5), HEATMAP_GRID (the shipped heatmap's),
# METHODS (all nine rows), POUR_FRANKA (G0,G2,G5), POUR_KUKA (G5,G6), PUSH_FRANKA
# (G0,G1,G2,G5), PUSH_KUKA (G5,G6). Also SWEEP_BATCH (episodes per batch, below) and
# FLIP_SWEEPS (the `flip` part's state-policy experiments, "heatmap case2").
set -euo pipefail
export PYTHONUNBUFFERED=1
# The parts run several programs side by side on the card, each allocating as it goes.
export XLA_PYTHON_CLIENT_PREALLOCATE=false
part=$1 work=$2 out=$3
STEPS=${STEPS:-18000} PUSH_STEPS=${PUSH_STEPS:-8000} BC_STEPS=${BC_STEPS:-20000}
BATCH=${BATCH:-2048} EPISODES=${EPISODES:-100}
POUR_DATA=${POUR_DATA:-results/datasets/pour_g0_cubic}
PUSH_DATA=${PUSH_DATA:-results/datasets/push_g0_above}
RETURN_DATA=${RETURN_DATA:-results/datasets/pour_g0_return}
POUR_OPTS="--option servo=cubic --option object_yaw=1.5707963267948966"
POURS="pour_small pour_default pour_return"
PUSH_OPTS="--option servo=cubic --start-pose tcp --max-steps 56"
PUSH_FIG_OPTS="--option servo=cubic --option start_pose=tcp --max-steps 56"
ALL=${METHODS:-dp,dp_adapt,dp_proj,dp_ap,dp_ap_posthoc,dp_ap_all,dp_guided,bc,oracle}
POUR_FRANKA=${POUR_FRANKA-G0,G2,G5} POUR_KUKA=${POUR_KUKA-G5,G6}  # empty: skip that arm
PICK_DATA=${PICK_DATA:-results/datasets/pick_place_g0_cubic} PICK_STEPS=${PICK_STEPS:-18000}
TILT_NOISE=${TILT_NOISE:-0.5}
HEATMAP_GRID=${HEATMAP_GRID:-}
# SWEEP_BATCH: the sweeps' episodes per compiled batch (empty: the sweep's default, 4,096 on a
# GPU). A sweep writes its cells batch by batch, so a smaller batch loses less to a machine
# that goes back mid-run (run C's pour, 2,700 episodes in one batch, wrote nothing in 20 min).
BATCH_OPT=${SWEEP_BATCH:+--batch $SWEEP_BATCH}
# every_method's and cubic_sweeps' sweeps log to their own files with the sweep's progress
# lines (a start line, then one per batch, the first after its compile), so a run that the
# machine's time stops says in its log how far it got.
FLIP_SWEEPS=${FLIP_SWEEPS:-heatmap case2}
PUSH_FRANKA=${PUSH_FRANKA:-G0,G1,G2,G5} PUSH_KUKA=${PUSH_KUKA:-G5,G6}
mkdir -p "$work" "$out"
self=${BASH_SOURCE[0]}

train() {  # name, then benchmarks.train's arguments
  local name=$1
  shift
  rm -rf "$work/run_$name" "$work/$name"
  python -m benchmarks.train --seed 0 --no-progress --out "$work/run_$name" \
    --export "$work/$name" "$@" > "$out/train_$name.log" 2>&1
  cp "$work/run_$name/log.jsonl" "$out/${name}_log.jsonl"
  echo "== trained $name $(date +%T)"
}

# The policies that are shipped, by their names here (benchmarks/perf/shipped.sh says how a
# part picks between WORK's and the shipped export).
# shellcheck source=benchmarks/perf/shipped.sh
. "$(dirname "${BASH_SOURCE[0]}")/shipped.sh"
declare -A SHIPPED=([pour_bc]=results/policies/pour/bc_cubic
  [pour_default]=results/policies/pour/diffusion_default_cubic)
policy_dir() {  # the export that policy NAME runs
  run_dir "$work" "$1" "${SHIPPED[$1]:-}"
}

# pour's BC: the shipped one (policy_dir finds it), so nothing to do
shipped_pour_bc() {
  [ -d "$(policy_dir pour_bc)" ] || { echo "== no pour BC: ${SHIPPED[pour_bc]} is missing" >&2; exit 1; }
}

# pour's default network: WORK/pour_default or the shipped one (run C's training), else
# trained here
train_pour_default() {
  [ -d "$(policy_dir pour_default)" ] && return 0
  # shellcheck disable=SC2086
  train pour_default --task pour --data "$POUR_DATA" --config default --steps "$STEPS" $COMMON
}

pour_opts() {  # the task options of pour policy $1's demonstrations
  if [ "$1" = pour_return ]; then echo "$POUR_OPTS --option return_height=0.09"; else echo "$POUR_OPTS"; fi
}

# The `train` part packs the small networks; the default network (43 MB exported) is packed by
# hand and shipped as pour/diffusion_default_cubic (the tree travels in parts: results/README.md).
SHIPPED_POURS="pour_small pour_return"
COMMON="--batch-size $BATCH --learning-rate 1e-3 --checkpoint-every 1000"
# The pour policy that `pour` runs: POUR_POLICY, else the best on Franka G0 (dp successes in
# the base sweeps; the first on a tie).
best_pour() {
  if [ -n "${POUR_POLICY:-}" ]; then echo "$POUR_POLICY"; return; fi
  python - "$out" $POURS <<'EOF'
import csv, sys
from pathlib import Path

out = Path(sys.argv[1])
score = {}
for name in sys.argv[2:]:
    path = out / f"base_{name}.csv"
    if path.exists():
        rows = [r for r in csv.DictReader(open(path)) if r["method"] == "dp"]
        score[name] = sum(int(r["successes"]) for r in rows)
order = sys.argv[2:]
print(max(score, key=lambda k: (score[k], -order.index(k))) if score else order[0])
EOF
}

# Every method of TASK on both arms with policy WORK/POLICY and BC WORK/BC, side by side on
# the card, then the dp-vs-dp_ap trajectory figure on one gripper per arm; exits with 1 if
# any of them failed. Arguments: TASK POLICY BC SUFFIX SWEEP_OPTS FIGURE_OPTS FRANKA_GRIPPERS
# KUKA_GRIPPERS FRANKA_FIGURE_GRIPPER KUKA_FIGURE_GRIPPER.
every_method() {
  local task=$1 policy=$2 bc=$3 suffix=$4 opts=$5 fig_opts=$6 status=0 arm grippers
  local -A on=([franka]=$7 [kuka]=$8) fig=([franka]=$9 [kuka]=${10})
  local pids=()
  for arm in franka kuka; do
    [ -n "${on[$arm]}" ] || continue
    # shellcheck disable=SC2086
    python -m benchmarks.sweep --task "$task" --robot "$arm" --grippers "${on[$arm]}" \
      --methods "$ALL" $opts --checkpoint "$(policy_dir "$policy")" --bc-checkpoint "$(policy_dir "$bc")" \
      --episodes "$EPISODES" $BATCH_OPT --out "$out/${task}_${arm}_$suffix.csv" \
      > "$out/${task}_$arm.log" 2>&1 &
    pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid" || status=1; done
  for arm in franka kuka; do
    [ -n "${on[$arm]}" ] || continue
    # shellcheck disable=SC2086
    python -m benchmarks.tools.plot_trajectory --task "$task" --robot "$arm" \
      --gripper "${fig[$arm]}" --methods dp,dp_ap $fig_opts --policy "$(policy_dir "$policy")" \
      --out "$out/${task}_${arm}_${suffix}_trajectory.png" || status=1
  done
  tail -n 14 "$out"/"${task}"_*_"$suffix".md
  exit "$status"
}

# benchmarks.reproduce's experiments NAMES with the cubic servos and the sweep options EXTRA,
# side by side on the card, each into OUT/<name>_SUFFIX.csv (HEATMAP_GRID shrinks the
# heatmap's grid), then each compared by compare_sweeps with its shipped sweep
# results/sweeps/<name>BASELINE.csv (BASELINE empty: the experiment's own) into
# OUT/<name>_SUFFIX_vs<BASELINE or _shipped>.md; returns 1 if any of them failed.
# Arguments: SUFFIX EXTRA NAMES...
cubic_sweeps() {
  local suffix=$1 extra=$2 name args status=0
  local pids=()
  shift 2
  for name in "$@"; do
    args=$(python -c "from benchmarks import reproduce; print(reproduce.EXPERIMENTS['$name'][0])")
    if [ "$name" = heatmap ] && [ -n "$HEATMAP_GRID" ]; then
      args=$(echo "$args" | sed "s/--grid [^ ]*/--grid $HEATMAP_GRID/")
    fi
    # shellcheck disable=SC2086
    python -m benchmarks.sweep $args --option servo=cubic $extra --episodes "$EPISODES" \
      $BATCH_OPT --seed 0 --out "$out/${name}_$suffix.csv" > "$out/${suffix}_$name.log" 2>&1 &
    pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid" || status=1; done
  local base=${BASELINE:-} against=${BASELINE:-_shipped}
  for name in "$@"; do  # which cells moved
    [ -f "$out/${name}_$suffix.csv" ] || continue
    python -m benchmarks.tools.compare_sweeps "results/sweeps/$name$base.csv" \
      "$out/${name}_$suffix.csv" --out "$out/${name}_${suffix}_vs$against.md" || status=1
  done
  for name in "$@"; do
    [ -f "$out/${name}_$suffix.md" ] && tail -n 14 "$out/${name}_$suffix.md"
  done
  grep -h "cells in both" "$out"/*_"${suffix}"_vs"$against".md || true
  return "$status"
}

case "$part" in
  train)
    echo "== train $(date +%T)"
    # shellcheck disable=SC2086
    {
      train pour_small --task pour --data "$POUR_DATA" \
        --config small --steps "$STEPS" $COMMON &
      train pour_default --task pour --data "$POUR_DATA" \
        --config default --steps "$STEPS" $COMMON &
      train pour_return --task pour --data "$RETURN_DATA" \
        --config small --steps "$STEPS" $COMMON &
      train push --task push --data "$PUSH_DATA" \
        --config small --steps "$PUSH_STEPS" $COMMON &
      train pour_bc --task pour --data "$POUR_DATA" \
        --config small --policy bc --steps "$BC_STEPS" &
      train push_bc --task push --data "$PUSH_DATA" \
        --config small --policy bc --steps "$BC_STEPS" &
      wait
    }
    for name in $POURS push pour_bc push_bc; do
      [ -d "$work/$name" ] || { echo "== $name did not train; its log ends:"; tail -n 5 "$out/train_$name.log"; exit 1; }
    done
    # shellcheck disable=SC2086
    tar -czf "$out/policies.tar.gz" -C "$work" $SHIPPED_POURS pour_bc push push_bc
    ;;
  base)
    echo "== pour's base policies on Franka G0 $(date +%T)"
    for name in $POURS; do
      # shellcheck disable=SC2086
      python -m benchmarks.sweep --task pour --robot franka \
        --grippers G0 --methods dp,dp_ap $(pour_opts "$name") --checkpoint "$work/$name" \
        --episodes "$EPISODES" --quiet --out "$out/base_$name.csv" &
    done
    wait
    tail -n 4 "$out"/base_pour_*.md
    ;;
  pour)
    pour=$(best_pour)
    echo "== pour with $pour $(date +%T)"
    shipped_pour_bc  # pour's BC and, for pour_default, the shipped network, unless in WORK
    if [ "$pour" = pour_default ]; then train_pour_default; fi
    every_method pour "$pour" pour_bc cubic "$(pour_opts "$pour")" "$(pour_opts "$pour")" \
      "$POUR_FRANKA" "$POUR_KUKA" G2 G6
    ;;
  push)
    echo "== push from above $(date +%T)"
    every_method push push push_bc above "$PUSH_OPTS" "$PUSH_FIG_OPTS" \
      "$PUSH_FRANKA" "$PUSH_KUKA" G1 G6
    ;;
  all)
    bash "$self" train "$work" "$out"
    bash "$self" base "$work" "$out"
    bash "$self" pour "$work" "$out" > "$out/pour.log" 2>&1 &
    p1=$!
    bash "$self" push "$work" "$out" > "$out/push.log" 2>&1 &
    p2=$!
    status=0
    wait "$p1" || status=1
    wait "$p2" || status=1
    tail -n 30 "$out/pour.log" "$out/push.log"
    exit "$status"
    ;;
  rerun)
    echo "== the shipped results with cubic servos $(date +%T)"
    cubic_sweeps cubic "" case1 case3 push_franka push_kuka heatmap
    exit $?
    ;;
  pick|pick_train)
    # pick-and-place's policies retrained on demonstrations collected with the cubic servos
    # (the shipped ones learnt the hold servos' motion), as the shipped ones were trained
    echo "== pick-and-place policies on cubic-servo demonstrations $(date +%T)"
    # shellcheck disable=SC2086
    {
      [ -d "$work/pick_cubic" ] || train pick_cubic --task pick_place --data "$PICK_DATA" \
        --config small --steps "$PICK_STEPS" $COMMON &
      [ -d "$work/pick_bc_cubic" ] || train pick_bc_cubic --task pick_place --data "$PICK_DATA" \
        --config small --policy bc --steps "$BC_STEPS" &
      wait
    }
    for name in pick_cubic pick_bc_cubic; do
      [ -d "$work/$name" ] || { echo "== $name did not train; its log ends:"; tail -n 5 "$out/train_$name.log"; exit 1; }
    done
    # named as they ship: results/policies/pick_place/{diffusion_cubic,bc_cubic}
    tar -czf "$out/pick_policies.tar.gz" -C "$work" \
      --transform 's,^pick_cubic,diffusion_cubic,;s,^pick_bc_cubic,bc_cubic,' pick_cubic pick_bc_cubic
    [ "$part" = pick_train ] && exit 0
    echo "== case 1 and case 3 with them $(date +%T)"
    cubic_sweeps retrained_cubic \
      "--checkpoint $work/pick_cubic --bc-checkpoint $work/pick_bc_cubic" case1 case3
    exit $?
    ;;
  heatmap)
    echo "== the heatmap with the cubic-servo policy $(date +%T)"
    cubic_sweeps retrained_cubic "--checkpoint $work/pick_cubic" heatmap
    exit $?
    ;;
  rest)
    echo "== the rest of the first run, and pick-and-place for the cubic default $(date +%T)"
    # pour's BC and (since run C) its default network are shipped: policy_dir finds them
    shipped_pour_bc
    status=0
    bash "$self" pick_train "$work" "$out" > "$out/pick_train.log" 2>&1 &
    pick=$!
    train_pour_default
    wait "$pick" || status=1
    bash "$self" pick "$work" "$out" > "$out/pick.log" 2>&1 &
    pick=$!
    # the tilt map (eq. 2) at work: the same episode with and without it, Franka G2 and G5,
    # the four small programs beside the every-method sweep (the longest part)
    figs=()
    for g in G2 G5; do
      for map in on off; do
        # shellcheck disable=SC2086
        python -m benchmarks.tools.plot_trajectory --task pour --robot franka --gripper "$g" \
          --methods dp_adapt,dp_ap --rotation-map "$map" $(pour_opts pour_default) \
          --policy "$(policy_dir pour_default)" --out "$out/pour_franka_${g}_rotation_${map}.png" \
          > "$out/rotation_${g}_${map}.log" 2>&1 &
        figs+=($!)
      done
    done
    POUR_POLICY=pour_default bash "$self" pour "$work" "$out" > "$out/pour.log" 2>&1 || status=1
    for pid in "${figs[@]}"; do wait "$pid" || status=1; done
    wait "$pick" || status=1
    # last: the heatmap (16,000 episodes) with the retrained policy
    bash "$self" heatmap "$work" "$out" > "$out/heatmap.log" 2>&1 || status=1
    tail -n 30 "$out/pour.log" "$out/pick.log" "$out/heatmap.log"
    exit "$status"
    ;;
  noise)
    # Does tilt noise in training (TrainConfig.tilt_noise_deg) stop the policies from keying
    # on sub-degree tool tilts? Pick-and-place on the cubic demonstrations and push from
    # above, each trained as shipped plus the noise, then case 1, case 3 and push from above
    # on both arms with the cubic servos, each compared with its run without the noise.
    echo "== tilt noise of $TILT_NOISE deg in training $(date +%T)"
    # shellcheck disable=SC2086
    {
      [ -d "$work/pick_noise" ] || train pick_noise --task pick_place --data "$PICK_DATA" \
        --config small --steps "$PICK_STEPS" --tilt-noise-deg "$TILT_NOISE" $COMMON &
      [ -d "$work/push_noise" ] || train push_noise --task push --data "$PUSH_DATA" \
        --config small --steps "$PUSH_STEPS" --tilt-noise-deg "$TILT_NOISE" $COMMON &
      wait
    }
    for name in pick_noise push_noise; do
      [ -d "$work/$name" ] || { echo "== $name did not train; its log ends:"; tail -n 5 "$out/train_$name.log"; exit 1; }
    done
    tar -czf "$out/noise_policies.tar.gz" -C "$work" \
      --transform 's,^pick_noise,pick_place/diffusion_cubic_tilt_noise,;s,^push_noise,push/above_tilt_noise,' \
      pick_noise push_noise
    status=0
    # against the same policy without the noise
    BASELINE=_retrained_cubic cubic_sweeps tilt_noise \
      "--checkpoint $work/pick_noise --bc-checkpoint results/policies/pick_place/bc_cubic" \
      case1 case3 > "$out/pick_noise.log" 2>&1 &
    picks=$!
    # shellcheck disable=SC2086
    for arm in franka kuka; do
      if [ "$arm" = franka ]; then grippers=$PUSH_FRANKA; else grippers=$PUSH_KUKA; fi
      python -m benchmarks.sweep --task push --robot "$arm" --grippers "$grippers" \
        --methods dp,dp_adapt,dp_proj,dp_ap,oracle $PUSH_OPTS --checkpoint "$work/push_noise" \
        --episodes "$EPISODES" --quiet --out "$out/push_above_${arm}_tilt_noise.csv" \
        > "$out/push_noise_$arm.log" 2>&1 || status=1
    done
    wait "$picks" || status=1
    for arm in franka kuka; do  # against the shipped push from above (no noise)
      [ -f "$out/push_above_${arm}_tilt_noise.csv" ] || continue
      python -m benchmarks.tools.compare_sweeps "results/sweeps/push_above_$arm.csv" \
        "$out/push_above_${arm}_tilt_noise.csv" \
        --out "$out/push_above_${arm}_tilt_noise_vs_shipped.md" || status=1
    done
    tail -n 40 "$out/pick_noise.log"
    tail -n 14 "$out"/push_above_*_tilt_noise.md
    exit "$status"
    ;;
  flip)
    # What the cubic default still needs from the state policies (results/README.md, "Next
    # on the GPU"): the heatmap and case 2 with the tilt-noise policy, compared with the
    # shipped hold sweeps, and pour with every method on the Franka with the tilt map on
    # (pour_default: the shipped one), beside the sweeps. FLIP_SWEEPS picks the state
    # policy's experiments (heatmap case2; run C finished the heatmap); FLIP_POUR=0 leaves
    # the pour out.
    echo "== the state policies' sweeps for the cubic default $(date +%T)"
    noise_policy=results/policies/pick_place/diffusion_cubic_tilt_noise
    shipped_pour_bc
    status=0
    # shellcheck disable=SC2086
    cubic_sweeps tilt_noise "--checkpoint $noise_policy --bc-checkpoint \
results/policies/pick_place/bc_cubic" $FLIP_SWEEPS > "$out/flip_pick.log" 2>&1 &
    pick=$!
    if [ "${FLIP_POUR:-1}" = 1 ]; then  # FLIP_POUR=0: the state policy's sweeps alone
      train_pour_default
      POUR_POLICY=pour_default POUR_KUKA="" bash "$self" pour "$work" "$out" > "$out/pour.log" \
        2>&1 || status=1
    fi
    wait "$pick" || status=1
    tail -n 30 "$out/flip_pick.log"
    [ ! -f "$out/pour.log" ] || tail -n 30 "$out/pour.log"
    exit "$status"
    ;;
  last)
    echo "== what the second run (git 2782b97) left: pour on the Franka, the heatmap $(date +%T)"
    # the shipped policies where they exist (pour's default network too, since run C)
    shipped_pour_bc
    [ -d "$work/pick_cubic" ] || cp -r results/policies/pick_place/diffusion_cubic "$work/pick_cubic"
    status=0
    bash "$self" heatmap "$work" "$out" > "$out/heatmap.log" 2>&1 &
    heat=$!
    train_pour_default
    # beside it, the adapting methods without the tilt map (eq. 2) where it acts: G2 and G5
    # (G0's TCP offset is the base's, so the map is the identity there)
    # shellcheck disable=SC2086
    python -m benchmarks.sweep --task pour --robot franka --grippers G2,G5 \
      --methods dp_adapt,dp_ap,dp_ap_posthoc,dp_ap_all,dp_guided $(pour_opts pour_default) \
      --option tilt_map=false --checkpoint "$(policy_dir pour_default)" --episodes "$EPISODES" --quiet \
      --out "$out/pour_franka_tilt_map_off.csv" > "$out/tilt_map_off.log" 2>&1 &
    flat=$!
    POUR_POLICY=pour_default POUR_KUKA="" bash "$self" pour "$work" "$out" > "$out/pour.log" 2>&1 \
      || status=1
    wait "$flat" || status=1
    wait "$heat" || status=1
    tail -n 30 "$out/pour.log" "$out/heatmap.log" "$out/pour_franka_tilt_map_off.md"
    exit "$status"
    ;;
  *)
    echo "unknown part $part: train, base, pour, push, all, rerun, pick, heatmap, rest, last, noise or flip" >&2
    exit 2
    ;;
esac
echo "== done $(date +%T)"
