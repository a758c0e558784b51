#!/usr/bin/env bash
# Runs A4, A5 and A6 and run B's checks on one card in one device session (results/README.md,
# "Next on the GPU"), when the session's 30 device minutes cannot hold them one after another:
#
#   bash benchmarks/perf/detached.sh start ROOT/b bash benchmarks/perf/one_card.sh ROOT
#
# 1. The physics part alone on the card (nothing else runs yet): the pick-and-place expert at
#    BATCH envs (16,384), one timed repeat, JAX backend then Warp backend, each under a cap of
#    PHYS_CAP seconds (300), into ROOT/b/out/physics_{jax,warp}.{json,log}.
# 2. Then runs A4 (tasks_gpu.sh last), A5 (tasks_gpu.sh noise) and A6 (vision_gpu.sh mask),
#    each a detached job in ROOT/t, ROOT/n and ROOT/v, side by side with run B's checks in this
#    job: warp_gpu.sh tests, render and contacts. Those checks' agreements and counts do not
#    depend on what else runs; their timings (the renderer's frames/s) share the card with
#    three training runs and are not the card's.
# Each job is then waited on, back to back: detached.sh wait ROOT/x SECONDS $OUT/x.
set -uo pipefail
export PYTHONUNBUFFERED=1
root=${1:?usage: one_card.sh ROOT}
BATCH=${BATCH:-16384} PHYS_CAP=${PHYS_CAP:-300}
here=$(dirname "${BASH_SOURCE[0]}")
out=$root/b/out
mkdir -p "$out"

for backend in jax warp; do
  echo "== physics_$backend at $BATCH envs, alone on the card $(date +%T)"
  timeout "$PHYS_CAP" python -m benchmarks.perf.throughput --parts physics --batch "$BATCH" \
    --repeats 1 --backend "$backend" --out "$out/physics_$backend.json" \
    > "$out/physics_$backend.log" 2>&1
  echo "== physics_$backend ended with status $? $(date +%T)"
  tail -n 4 "$out/physics_$backend.log"
done

bash "$here/detached.sh" start "$root/t" bash "$here/tasks_gpu.sh" last "$root/t" "$root/t/out"
bash "$here/detached.sh" start "$root/n" bash "$here/tasks_gpu.sh" noise "$root/n" "$root/n/out"
bash "$here/detached.sh" start "$root/v" bash "$here/vision_gpu.sh" mask "$root/v" "$root/v/out"

status=0
for part in tests render contacts; do
  bash "$here/warp_gpu.sh" "$part" "$root/b" "$out" || status=1
done
exit "$status"
