#!/usr/bin/env bash
# The grasp map's GPU run, in parts that each fit one 10-minute device call:
#
#   bash benchmarks/perf/grasp_gpu.sh ggcnn WORK OUT   # GG-CNN: views, training, measurements
#   bash benchmarks/perf/grasp_gpu.sh measure WORK OUT # GG-CNN: measure GGCNN's (trained) again
#   bash benchmarks/perf/grasp_gpu.sh train WORK OUT   # the "ours" policy (DP3 + G*prob)
#   bash benchmarks/perf/grasp_gpu.sh case1 WORK OUT   # Table I case 1 with every paper row
#   bash benchmarks/perf/grasp_gpu.sh case2 WORK OUT   # case 2 (the unseen banana)
#   bash benchmarks/perf/grasp_gpu.sh case3 WORK OUT   # case 3 (Kuka, 22 cm platform)
#   bash benchmarks/perf/grasp_gpu.sh cases WORK OUT   # the three cases side by side
#   bash benchmarks/perf/grasp_gpu.sh rest WORK OUT    # what the first run (git d796e53) left:
#                                                      # train, then cases, with GGCNN's map
#   bash benchmarks/perf/grasp_gpu.sh all WORK OUT     # all five: ggcnn, train, then the
#                                                      # three cases side by side on the card;
#                                                      # with GGCNN set (a trained one, e.g.
#                                                      # results/policies/grasp/ggcnn), measure
#                                                      # beside train instead of ggcnn first
#
# `all` runs past one call's 10 minutes; start it with benchmarks/perf/detached.sh:
#   bash benchmarks/perf/detached.sh start /tmp/work bash benchmarks/perf/grasp_gpu.sh all /tmp/work /tmp/work/out
#   bash benchmarks/perf/detached.sh wait /tmp/work 560 $OUT      # again, call after call
#
# WORK keeps what later parts read (on a warm device machine it survives between calls):
# WORK/ggcnn (the GG-CNN), WORK/run_ours and WORK/ours (the exported policy). OUT gets what
# comes back: ggcnn.tar.gz (unpack into results/policies/grasp/), ours.tar.gz (unpack into
# results/policies/pick_place/), the training logs, and the sweeps' CSV/MD/PNG/JSON.
# The case parts read the policy from OURS_POLICY (default WORK/ours, else the shipped one).
# Sizes shrink for a CPU rehearsal through the environment: VIEWS (GG-CNN training views per
# object, 16384), GG_STEPS (6000), GRASP_EPISODES (100), STEPS (policy training steps, 18000),
# BATCH (2048), EPISODES (100 per sweep cell), GRIPPERS1 (case 1/2 grippers, G0..G5),
# DATA (results/datasets/pick_place_g0_states).
set -euo pipefail
export PYTHONUNBUFFERED=1
part=$1 work=$2 out=$3
VIEWS=${VIEWS:-16384} GG_STEPS=${GG_STEPS:-6000} GRASP_EPISODES=${GRASP_EPISODES:-100}
TEST_VIEWS=${TEST_VIEWS:-512} STEPS=${STEPS:-18000} BATCH=${BATCH:-2048}
EPISODES=${EPISODES:-100} GRIPPERS1=${GRIPPERS1:-G0,G1,G2,G3,G4,G5}
DATA=${DATA:-results/datasets/pick_place_g0_states}
ROWS=dp,dp_ap,dp3,dp3_ap,ours_wo_ap,ours,bc,oracle
mkdir -p "$work" "$out"
self=${BASH_SOURCE[0]}
if [ -z "${OURS_POLICY:-}" ]; then
  if [ -d "$work/ours" ]; then OURS_POLICY=$work/ours; else OURS_POLICY=results/policies/pick_place/ours; fi
fi
case "$part" in
  ggcnn)
    echo "== GG-CNN $(date +%T)"
    rm -rf "$work/ggcnn"
    python -m benchmarks.train_ggcnn --out "$work/ggcnn" --views "$VIEWS" --steps "$GG_STEPS" \
      --episodes "$GRASP_EPISODES" --test-views "$TEST_VIEWS"
    tar -czf "$out/ggcnn.tar.gz" -C "$work" ggcnn
    ;;
  measure)
    echo "== GG-CNN measured again $(date +%T)"
    rm -rf "$work/measured"
    python -m benchmarks.train_ggcnn --measure "${GGCNN:?measure needs GGCNN, a trained GG-CNN}" \
      --out "$work/measured/ggcnn" --episodes "$GRASP_EPISODES" --test-views "$TEST_VIEWS"
    tar -czf "$out/ggcnn.tar.gz" -C "$work/measured" ggcnn
    ;;
  train)
    echo "== train ours $(date +%T)"
    python -m benchmarks.train --task pick_place --data "$DATA" --config small --seed 0 \
      --no-progress --checkpoint-every 1000 --batch-size "$BATCH" --learning-rate 1e-3 \
      --steps "$STEPS" --out "$work/run_ours" --observation pointcloud --camera scene \
      --points 512 --grasp-map "${GGCNN:-$work/ggcnn}" --export "$work/ours"
    tar -czf "$out/ours.tar.gz" -C "$work" ours
    cp "$work/run_ours/log.jsonl" "$out/ours_log.jsonl"
    ;;
  case1|case2|case3)
    case "$part" in
      case1) scene="--robot franka --object block --platform-h 0.09 --grippers $GRIPPERS1" ;;
      case2) scene="--robot franka --object banana --platform-h 0.09 --grippers $GRIPPERS1" ;;
      case3) scene="--robot kuka --object block --platform-h 0.22 --grippers G5,G6" ;;
    esac
    echo "== $part with every Table I row $(date +%T)"
    # shellcheck disable=SC2086
    python -m benchmarks.sweep --task pick_place $scene --methods "$ROWS" \
      --ours-checkpoint "$OURS_POLICY" --episodes "$EPISODES" --out "$out/${part}_vision.csv"
    ;;
  cases)
    # The three sweeps share the card, each allocating as it goes, and their compiles (on
    # the host's cores) overlap the others' episodes. A sweep that fails beside the others
    # (out of memory, say) resumes alone afterwards from the cells it finished.
    pids=()
    status=0
    for c in case1 case2 case3; do
      XLA_PYTHON_CLIENT_PREALLOCATE=false bash "$self" "$c" "$work" "$out" > "$out/$c.log" 2>&1 &
      pids+=($!)
    done
    for i in 0 1 2; do
      c=case$((i + 1))
      if wait "${pids[$i]}"; then
        echo "== $c ok"; tail -n 25 "$out/$c.log"
      else
        echo "== $c failed beside the others; its log ends:"; tail -n 5 "$out/$c.log"
        echo "== $c again, alone"
        bash "$self" "$c" "$work" "$out" > "$out/$c.alone.log" 2>&1 || status=1
        tail -n 25 "$out/$c.alone.log"
      fi
    done
    exit "$status"
    ;;
  rest)
    : "${GGCNN:?rest needs GGCNN, a trained GG-CNN (e.g. results/policies/grasp/ggcnn)}"
    bash "$self" train "$work" "$out"
    bash "$self" cases "$work" "$out"
    ;;
  all)
    if [ -n "${GGCNN:-}" ]; then
      bash "$self" measure "$work" "$out" > "$out/measure.log" 2>&1 &
      measuring=$!
      bash "$self" train "$work" "$out"
    else
      bash "$self" ggcnn "$work" "$out"
      bash "$self" train "$work" "$out"
    fi
    status=0
    bash "$self" cases "$work" "$out" || status=1
    if [ -n "${measuring:-}" ]; then
      if wait "$measuring"; then echo "== measure ok"; else echo "== measure failed"; status=1; fi
      tail -n 40 "$out/measure.log"
    fi
    exit "$status"
    ;;
  *)
    echo "unknown part $part: ggcnn, measure, train, case1, case2, case3, cases, rest or all" >&2
    exit 2
    ;;
esac
echo "== done $(date +%T)"
