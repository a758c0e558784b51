#!/usr/bin/env bash
# The MJX-Warp backend on a GPU, side by side with the JAX backend on the same card (issue 30):
#
#   bash benchmarks/perf/warp_gpu.sh tests WORK OUT     # the backend tests on the card
#   bash benchmarks/perf/warp_gpu.sh physics WORK OUT   # physics part, both backends, 4,096 and
#                                                       # 16,384 envs, then the edge-capsule pads
#   bash benchmarks/perf/warp_gpu.sh loop WORK OUT      # the full loop at 16,384 envs with Warp
#   bash benchmarks/perf/warp_gpu.sh sweep WORK OUT     # reproduce's experiments (CASES) with Warp
#   bash benchmarks/perf/warp_gpu.sh contacts WORK OUT  # Warp's contact and row use per phase
#   bash benchmarks/perf/warp_gpu.sh render WORK OUT    # MuJoCo Warp's depth renderer against the
#                                                       # JAX ray caster: agreement, frames/s
#   bash benchmarks/perf/warp_gpu.sh all WORK OUT       # all six: tests, render, then the rest
#
# It needs warp-lang importable (the 149 MB wheel travels in parts: benchmarks/perf/wheel_parts.py
# and results/README.md, "Next on the GPU"). `all` runs past one call's 10 minutes; start it with
# benchmarks/perf/detached.sh (WORK/out comes back with each `wait`):
#   bash benchmarks/perf/detached.sh start /tmp/warp bash benchmarks/perf/warp_gpu.sh all /tmp/warp /tmp/warp/out
#   bash benchmarks/perf/detached.sh wait /tmp/warp 530 $OUT
# Every part writes its JSON/CSV into OUT as it finishes; a part that fails is reported and the
# next one runs. Sizes shrink through the environment for a CPU rehearsal: BATCHES (physics
# batches, 4096,16384), LOOP_BATCH (16384), EPISODES (case-1 episodes per cell, 100), REPEATS (2),
# RENDER_BATCHES (1024,4096), CASES (the sweep part's experiments of
# benchmarks.reproduce, "case1 case2 case3"; e.g. "push_franka pour_franka pour_kuka").
set -uo pipefail
export PYTHONUNBUFFERED=1
part=$1 work=$2 out=$3
BATCHES=${BATCHES:-4096,16384} LOOP_BATCH=${LOOP_BATCH:-16384} EPISODES=${EPISODES:-100}
REPEATS=${REPEATS:-2} RENDER_BATCHES=${RENDER_BATCHES:-1024,4096}
CASES=${CASES:-case1 case2 case3}
mkdir -p "$work" "$out"
self=${BASH_SOURCE[0]}
tp="python -m benchmarks.perf.throughput"

run() {  # name, then the command: its log in OUT/name.log, its wall time and status echoed
  local name=$1 t0=$SECONDS status
  shift
  echo "== $name $(date +%T)"
  "$@" > "$out/$name.log" 2>&1
  status=$?
  echo "== $name ended with status $status after $((SECONDS - t0)) s"
  tail -n 4 "$out/$name.log"
  return "$status"
}

case "$part" in
  tests)
    # on the card (the test suite's conftest puts JAX on the CPU unless JAX_PLATFORMS says otherwise)
    run tests env JAX_PLATFORMS=cuda python -m pytest -q -p no:xdist -o addopts="" \
      tests/test_physics_backends.py tests/test_contacts.py
    ;;
  physics)
    status=0
    for backend in jax warp; do
      run "physics_$backend" $tp --parts physics --batch "$BATCHES" --repeats "$REPEATS" \
        --backend "$backend" --out "$out/physics_$backend.json" || status=1
    done
    for backend in jax warp; do
      run "physics_edge_$backend" $tp --parts physics --batch "${BATCHES##*,}" \
        --repeats "$REPEATS" --pad-contact edge --backend "$backend" \
        --out "$out/physics_edge_$backend.json" || status=1
    done
    exit "$status"
    ;;
  loop)
    run loop_warp $tp --parts loop --batch "$LOOP_BATCH" --repeats 1 --backend warp \
      --out "$out/loop_warp.json"
    ;;
  sweep)
    # reproduce's experiments with Warp (Table I's cases with every row, state and point-cloud:
    # `--methods all`; push and pour with their own rows): the outcomes the JAX backend's
    # shipped records are read against
    status=0
    for case in $CASES; do
      rows=""
      [[ $case == case[123] ]] && rows="--methods all"
      # shellcheck disable=SC2046,SC2086
      run "${case}_warp" python -m benchmarks.sweep $(python -c \
        "from benchmarks import reproduce; print(reproduce.EXPERIMENTS['$case'][0])") \
        $rows --episodes "$EPISODES" --seed 0 --backend warp --quiet \
        --out "$out/${case}_warp.csv" || status=1
    done
    exit "$status"
    ;;
  contacts)
    run contacts_warp python -m benchmarks.perf.contacts --task pick_place --robot franka \
      --grippers G0,G1,G2,G3,G4,G5 --episodes 16 --backend warp --out "$out/contacts_warp.json"
    ;;
  render)
    # the test suite's conftest puts JAX on the CPU unless JAX_PLATFORMS says otherwise
    status=0
    run render_tests env JAX_PLATFORMS=cuda python -m pytest -q -p no:xdist -o addopts="" \
      tests/test_warp_depth.py || status=1
    run render_bench python -m benchmarks.perf.warp_depth_bench --batch "$RENDER_BATCHES" \
      --camera scene,hand --repeats 3 --out "$out/warp_depth.json" || status=1
    exit "$status"
    ;;
  all)
    status=0
    for p in tests render physics loop sweep contacts; do
      bash "$self" "$p" "$work" "$out" || status=1
    done
    exit "$status"
    ;;
  *)
    echo "unknown part $part: tests, render, physics, loop, sweep, contacts or all" >&2
    exit 2
    ;;
esac
