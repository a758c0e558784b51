#!/usr/bin/env bash
# Run D (results/README.md, "Next on the GPU"): the records that the cubic default still lacks,
# side by side on one card, no training (every policy they run is shipped):
#
#   bash benchmarks/perf/cubic_records.sh ROOT
#
# starts three detached jobs (benchmarks/perf/detached.sh), each writing under its own folder:
#   ROOT/f  tasks_gpu.sh flip with FLIP_SWEEPS=case2: case 2 with the tilt-noise policy
#           (case2_tilt_noise.*) beside pour with every method on the Franka
#           (pour_franka_cubic.*);
#   ROOT/k  tasks_gpu.sh pour on the Kuka alone (pour_kuka_cubic.*);
#   ROOT/v  vision_gpu.sh cubic: Table I's cases 1-3 with every paper row
#           (case{1,2,3}_vision_cubic.*).
# Then, call after call until all three have ended,
#   bash benchmarks/perf/cubic_records.sh ROOT wait SECONDS $OUT
# waits up to SECONDS in all and packs each job's output into $OUT/f, $OUT/k and $OUT/v
# (benchmarks/perf/detached.sh wait on each in turn); it exits 0 once all three ended well,
# 3 while one still runs, 1 if one failed.
# SWEEP_BATCH (900 for the state and pour sweeps, VISION_BATCH 1024 for the point-cloud ones)
# makes each sweep write its cells batch by batch and bounds its memory; EPISODES (100) and
# SWEEP_EPISODES shrink a rehearsal; CUBIC_JOBS ("f k v") picks the jobs to start and wait on.
set -euo pipefail
root=${1:?usage: cubic_records.sh ROOT [wait SECONDS OUT]}
here=$(dirname "${BASH_SOURCE[0]}")
jobs=${CUBIC_JOBS:-f k v}  # which of the three to start and wait on
if [ "${2:-}" = wait ]; then
  seconds=${3:?usage: cubic_records.sh ROOT wait SECONDS OUT} back=${4:?usage: cubic_records.sh ROOT wait SECONDS OUT}
  end=$((SECONDS + seconds)) status=0
  for job in $jobs; do
    left=$((end - SECONDS)); [ "$left" -gt 0 ] || left=0
    echo "=== job $job (waiting up to $left s) $(date +%T)"
    rc=0; bash "$here/detached.sh" wait "$root/$job" "$left" "$back/$job" || rc=$?
    if [ "$rc" = 3 ]; then [ "$status" = 1 ] || status=3; elif [ "$rc" != 0 ]; then status=1; fi
  done
  command -v nvidia-smi > /dev/null && nvidia-smi --query-gpu=memory.used,memory.total,utilization.gpu --format=csv,noheader
  exit "$status"
fi
batch=${SWEEP_BATCH:-900} vision_batch=${VISION_BATCH:-1024}
export PYTHONUNBUFFERED=1
if [[ " $jobs " == *" f "* ]]; then
  FLIP_SWEEPS=case2 SWEEP_BATCH=$batch bash "$here/detached.sh" start "$root/f" \
    bash "$here/tasks_gpu.sh" flip "$root/f" "$root/f/out"
fi
if [[ " $jobs " == *" k "* ]]; then
  POUR_POLICY=pour_default POUR_FRANKA="" SWEEP_BATCH=$batch bash "$here/detached.sh" start \
    "$root/k" bash "$here/tasks_gpu.sh" pour "$root/k" "$root/k/out"
fi
if [[ " $jobs " == *" v "* ]]; then
  SWEEP_BATCH=$vision_batch bash "$here/detached.sh" start "$root/v" \
    bash "$here/vision_gpu.sh" cubic "$root/v" "$root/v/out"
fi
