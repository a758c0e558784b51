#!/usr/bin/env bash
# The point-cloud policy's GPU run, in two parts (each inside one 10-minute device call):
#
#   bash benchmarks/perf/vision_gpu.sh train WORK OUT   # train DP3 on pick_place_g0_states
#   bash benchmarks/perf/vision_gpu.sh eval  WORK OUT   # loop speed, case 1 with the dp3 rows
#   bash benchmarks/perf/vision_gpu.sh mask  WORK OUT   # DP3 trained without the arm's links in
#                                                       # its clouds (--mask-arm), then case 1
#                                                       # and case 3 with its dp3 rows
#   bash benchmarks/perf/vision_gpu.sh cubic WORK OUT  # the point-cloud policies for the cubic
#                                                       # default: dp3 and ours trained on the
#                                                       # cubic demonstrations with tilt noise,
#                                                       # then Table I's cases 1-3 with every
#                                                       # paper row and cubic servos
#
# WORK holds the training run, OUT what comes back: the exported policy as a tarball (unpack
# it into results/policies/pick_place/, where the eval part and the sweep read it) and its
# training log; then the throughput JSON and the sweep's CSV/MD/PNG/JSON. The state rows run
# the shipped state policy.
# Sizes shrink for a CPU rehearsal through the environment: STEPS (training steps, 18000),
# BATCH (2048), SWEEP_EPISODES (100), GRIPPERS (G0..G5), TP_BATCH (4096, the throughput batch),
# DATA (the dataset, results/datasets/pick_place_g0_states), DP3_POLICY (where eval reads the
# policy, results/policies/pick_place/dp3). `mask` packs dp3_mask.tar.gz (unpack into
# results/policies/pick_place/) and writes {case1,case3,kuka_9cm}_vision_mask_arm.*; a
# WORK/dp3_mask already there (the shipped one, copied) is used instead of training it.
# `cubic` packs dp3_cubic.tar.gz and ours_cubic.tar.gz and writes case{1,2,3}_vision_cubic.*
# (the state rows from pick_place/diffusion_cubic_tilt_noise, BC from bc_cubic; TILT_NOISE deg
# of tilt noise, 0.5; CUBIC_DATA, results/datasets/pick_place_g0_cubic; GGCNN, the shipped
# grasp network).
set -euo pipefail
part=$1 work=$2 out=$3
STEPS=${STEPS:-18000} BATCH=${BATCH:-2048} CKPT_EVERY=${CKPT_EVERY:-1000}
SWEEP_EPISODES=${SWEEP_EPISODES:-100} GRIPPERS=${GRIPPERS:-G0,G1,G2,G3,G4,G5}
BATCH_OPT=${SWEEP_BATCH:+--batch $SWEEP_BATCH}  # episodes per sweep batch (empty: the sweep's)
TP_BATCH=${TP_BATCH:-4096} DATA=${DATA:-results/datasets/pick_place_g0_states}
STATE_POLICY=results/policies/pick_place/diffusion
DP3_POLICY=${DP3_POLICY:-results/policies/pick_place/dp3}
mkdir -p "$work" "$out"
train_dp3() {  # NAME [extra train arguments]: the shipped dp3 recipe, exported to WORK/NAME
  local name=$1
  shift
  echo "== train $name $(date +%T)"
  python -m benchmarks.train --task pick_place --data "$DATA" --config small --seed 0 \
    --no-progress --checkpoint-every "$CKPT_EVERY" --batch-size "$BATCH" --learning-rate 1e-3 \
    --steps "$STEPS" --out "$work/run_$name" --observation pointcloud --camera scene \
    --points 512 --export "$work/$name" "$@"
  tar -czf "$out/$name.tar.gz" -C "$work" "$name"
  cp "$work/run_$name/log.jsonl" "$out/${name}_log.jsonl"
}
if [ "$part" = train ]; then
  train_dp3 dp3
elif [ "$part" = mask ]; then
  # Is it the arm in the picture? The same policy trained and run with the arm's links left
  # out of every cloud (VisionConfig.mask_arm), on the Franka (case 1) and the Kuka (case 3).
  [ -d "$work/dp3_mask" ] || train_dp3 dp3_mask --mask-arm
  status=0
  python -m benchmarks.sweep --task pick_place --robot franka --object block --platform-h 0.09 \
    --grippers "$GRIPPERS" --methods dp3,dp3_ap,oracle --dp3-checkpoint "$work/dp3_mask" \
    --episodes "$SWEEP_EPISODES" --quiet --out "$out/case1_vision_mask_arm.csv" || status=1
  python -m benchmarks.sweep --task pick_place --robot kuka --object block --platform-h 0.22 \
    --grippers G5,G6 --methods dp3,dp3_ap,oracle --dp3-checkpoint "$work/dp3_mask" \
    --episodes "$SWEEP_EPISODES" --quiet --out "$out/case3_vision_mask_arm.csv" || status=1
  # the Kuka with the training platform (9 cm): the arm apart from the platform
  python -m benchmarks.sweep --task pick_place --robot kuka --object block --platform-h 0.09 \
    --grippers G5,G6 --methods dp3,dp3_ap,oracle --dp3-checkpoint "$work/dp3_mask" \
    --episodes "$SWEEP_EPISODES" --quiet --out "$out/kuka_9cm_vision_mask_arm.csv" || status=1
  tail -n 14 "$out"/*_vision_mask_arm.md
  exit "$status"
elif [ "$part" = cubic ]; then
  # The cubic servos as every task's default need point-cloud policies that learnt their
  # motion, and that do not key on sub-degree tool tilts (the state policy's lesson).
  DATA=${CUBIC_DATA:-results/datasets/pick_place_g0_cubic}
  noise=${TILT_NOISE:-0.5} ggcnn=${GGCNN:-results/policies/grasp/ggcnn}
  status=0 pids=()
  # the shipped ones (run C's trainings) run in place, so that the rows' `checkpoint` names
  # the shipped path; trained into WORK only where neither WORK nor the tree has them
  # shellcheck source=benchmarks/perf/shipped.sh
  . "$(dirname "${BASH_SOURCE[0]}")/shipped.sh"
  declare -A dir=()
  for name in dp3_cubic ours_cubic; do
    dir[$name]=$(run_dir "$work" "$name" "results/policies/pick_place/$name")
  done
  [ -d "${dir[dp3_cubic]}" ] || { train_dp3 dp3_cubic --tilt-noise-deg "$noise" & pids+=($!); }
  [ -d "${dir[ours_cubic]}" ] || {
    train_dp3 ours_cubic --tilt-noise-deg "$noise" --grasp-map "$ggcnn" & pids+=($!)
  }
  for pid in "${pids[@]}"; do wait "$pid" || status=1; done
  [ "$status" = 0 ] || exit 1
  # the three cases side by side (each sweep resumes from its CSV when rerun)
  pids=()
  for case in case3 case1 case2; do
    echo "== ${case}_vision with cubic servos $(date +%T)"
    # shellcheck disable=SC2046
    python -m benchmarks.sweep $(python -c "from benchmarks import reproduce; \
print(reproduce.EXPERIMENTS['${case}_vision'][0])") --option servo=cubic \
      --checkpoint results/policies/pick_place/diffusion_cubic_tilt_noise \
      --bc-checkpoint results/policies/pick_place/bc_cubic --dp3-checkpoint "${dir[dp3_cubic]}" \
      --ours-checkpoint "${dir[ours_cubic]}" --episodes "$SWEEP_EPISODES" $BATCH_OPT --seed 0 \
      --out "$out/${case}_vision_cubic.csv" > "$out/${case}_vision_cubic.log" 2>&1 &
    pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid" || status=1; done
  tail -n 14 "$out"/case*_vision_cubic.md
  exit "$status"
elif [ "$part" = eval ]; then
  echo "== throughput $(date +%T)"
  python -m benchmarks.perf.vision_throughput --task pick_place \
    --state-checkpoint "$STATE_POLICY" --vision-checkpoint "$DP3_POLICY" \
    --batch "$TP_BATCH" --out "$out/vision_throughput.json"
  echo "== case 1 with point clouds $(date +%T)"
  python -m benchmarks.sweep --task pick_place --robot franka --object block --platform-h 0.09 \
    --grippers "$GRIPPERS" --methods dp,dp_ap,dp3,dp3_ap,oracle \
    --dp3-checkpoint "$DP3_POLICY" --episodes "$SWEEP_EPISODES" --out "$out/case1_vision.csv"
else
  echo "unknown part $part: train, eval, mask or cubic" >&2
  exit 2
fi
echo "== done $(date +%T)"
