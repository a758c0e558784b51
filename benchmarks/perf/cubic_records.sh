#!/usr/bin/env bash
# Run D (results/README.md, "Next on the GPU"): the records that the cubic default still lacks,
# side by side on one card, no training (every policy they run is shipped):
#
#   bash benchmarks/perf/cubic_records.sh ROOT
#
# starts three detached jobs (benchmarks/perf/detached.sh), each writing under its own folder:
#   ROOT/c  tasks_gpu.sh flip with FLIP_SWEEPS=case2 FLIP_POUR=0: case 2 with the tilt-noise
#           policy (case2_tilt_noise.*);
#   ROOT/p  tasks_gpu.sh pour with the shipped default network: every method on the Franka
#           G0/G2/G5 and the Kuka G5/G6 side by side (pour_{franka,kuka}_cubic.*), then the
#           trajectory figures;
#   ROOT/v  vision_gpu.sh cubic: Table I's cases 1-3 with every paper row
#           (case{1,2,3}_vision_cubic.*).
# Then, call after call until all have ended,
#   bash benchmarks/perf/cubic_records.sh ROOT wait SECONDS $OUT
# waits up to SECONDS in all and packs each job's output into $OUT/c, $OUT/p and $OUT/v
# (benchmarks/perf/detached.sh wait on each in turn); it exits 0 once all ended well, 3 while
# one still runs, 1 if one failed.
# SWEEP_BATCH (900 for case 2, POUR_BATCH 300 for pour, VISION_BATCH 512 for the point-cloud
# sweeps) makes each sweep write its cells batch by batch and bounds its memory: six programs
# at 900 and 1,024 filled an H100's 80 GB (a point-cloud batch of 1,024 asked for 16 GB at
# once), and pour's first batch of 900 had not ended after 7 minutes among them.
# Job p resumes from any pour cells under results/sweeps/partial/ (a record filled across
# sessions, as pour's shipped one was), copied into ROOT/p/out unless a file of that name is
# already there; with none, it runs every cell.
# EPISODES (100) and SWEEP_EPISODES shrink a rehearsal; CUBIC_JOBS ("c p v") picks the jobs
# to start and wait on.
set -euo pipefail
root=${1:?usage: cubic_records.sh ROOT [wait SECONDS OUT]}
here=$(dirname "${BASH_SOURCE[0]}")
jobs=${CUBIC_JOBS:-c p v}  # which of the three to start and wait on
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
batch=${SWEEP_BATCH:-900} pour_batch=${POUR_BATCH:-300} vision_batch=${VISION_BATCH:-512}
export PYTHONUNBUFFERED=1
if [[ " $jobs " == *" c "* ]]; then
  FLIP_SWEEPS=case2 FLIP_POUR=0 SWEEP_BATCH=$batch bash "$here/detached.sh" start "$root/c" \
    bash "$here/tasks_gpu.sh" flip "$root/c" "$root/c/out"
fi
if [[ " $jobs " == *" p "* ]]; then
  # Cells run earlier (results/sweeps/partial/, if any) seed the sweeps, which resume from
  # them; a file already under ROOT/p/out holds at least those cells (a rerun of this job) and
  # stays.
  mkdir -p "$root/p/out"
  for f in results/sweeps/partial/pour_*_cubic.csv results/sweeps/partial/pour_*_cubic.json; do
    if [ -e "$f" ] && [ ! -e "$root/p/out/$(basename "$f")" ]; then cp "$f" "$root/p/out/"; fi
  done
  POUR_POLICY=pour_default SWEEP_BATCH=$pour_batch bash "$here/detached.sh" start "$root/p" \
    bash "$here/tasks_gpu.sh" pour "$root/p" "$root/p/out"
fi
if [[ " $jobs " == *" v "* ]]; then
  SWEEP_BATCH=$vision_batch bash "$here/detached.sh" start "$root/v" \
    bash "$here/vision_gpu.sh" cubic "$root/v" "$root/v/out"
fi
