#!/bin/bash
# The GPU measurements of results/perf/ in three stages, each one device call:
#
#   LIMIT=560 [BACKEND=jax|warp] bash benchmarks/perf/perf_suite.sh A|B|C OUTDIR
#
# BACKEND (jax, the default, or warp: MJX-Warp, which needs warp-lang) steps every MJX part;
# with warp the parts' names (and so their walls and caps) end in _warp.
# A: issue 30's targets in one record (OUTDIR/r/dev.json): the full loop at 16,384 envs with
#    the sequential and threaded references, physics at the same batch, the case-1 sweep.
# B: physics with XLA's triton GEMM flag (JAX only: the flag tunes XLA's GEMMs, and Warp's
#    physics has none), physics with the edge-capsule pads, the roofline (JAX only).
# C: the replay of the loop's actions at 4,096, physics at 256, 1,024 and 4,096 (the plot).
# BATCH (default 16384) is the batch of A's loop and physics and of B's triton and edge parts:
# smaller for a CPU rehearsal of the script.
#
# Each part is capped (and the whole stage by LIMIT seconds): its cap is 1.5 x what it took
# last time on this card + 60 s (`benchmarks/perf/part_walls.py`, results/perf/part_walls.json),
# else the default below (set from the H200 record of issue 30: physics at 16,384 envs took
# 133 s at one repeat; the loop at 16,384 printed nothing in 480 s, its setup then stacking
# 16,384 method switches one by one, which `methods.mixed_batch` no longer does). Each
# finished part's wall time goes to OUTDIR/r/walls.json; fold it into the record with
# `python -m benchmarks.perf.part_walls merge OUTDIR/r/walls.json`. Under
# benchmarks/perf/detached.sh a stage outlives one call: give it LIMIT=3600 or so. Its log and
# JSON go to OUTDIR/r/ and OUTDIR/perf.tgz is repacked after each part, so a stage cut short
# keeps what finished. A part that fails, runs past its cap or is skipped for lack of time makes
# the stage exit 1 (its log or skipped.txt says why); the later parts still run.
set -u
export PYTHONUNBUFFERED=1
STAGE=${1:?stage A, B or C}; OUTDIR=${2:?output directory}
[[ $STAGE == [ABC] ]] || { echo "perf_suite.sh: stage must be A, B or C, got '$STAGE'" >&2; exit 2; }
LIMIT=${LIMIT:-540}
[[ $LIMIT =~ ^[0-9]+$ ]] && ((LIMIT >= 60 && LIMIT <= 86400)) ||
  { echo "perf_suite.sh: LIMIT=$LIMIT: allowed an integer in [60, 86400] (seconds)" >&2; exit 2; }
BACKEND=${BACKEND:-jax}
[[ $BACKEND == jax || $BACKEND == warp ]] ||
  { echo "perf_suite.sh: BACKEND=$BACKEND: allowed jax or warp" >&2; exit 2; }
SFX=""; [[ $BACKEND == warp ]] && SFX=_warp
BATCH=${BATCH:-16384}
[[ $BATCH =~ ^[0-9]+$ ]] && ((BATCH >= 1 && BATCH <= 1048576)) ||
  { echo "perf_suite.sh: BATCH=$BATCH: allowed an integer in [1, 1048576] (envs)" >&2; exit 2; }
START=$(date +%s)
R=$OUTDIR/r; mkdir -p "$R"
{ nvidia-smi --query-gpu=name,clocks.sm,clocks.mem,memory.total --format=csv
  python3 -c "import jax, mujoco; print(jax.__version__, mujoco.__version__, jax.devices())"
} > "$R/card.txt" 2>&1
CARD=$(nvidia-smi --query-gpu=name --format=csv,noheader 2>/dev/null | head -1)
echo "card: ${CARD:-none}, stage $STAGE, backend $BACKEND"
FAILED=""
pack() { tar czf "$OUTDIR/perf.tgz" -C "$OUTDIR" r; }
part() {  # part NAME DEFAULT_CAP_S CMD...  (NAME gets the backend's suffix)
  local name=$1$SFX cap; shift
  cap=$(python3 -m benchmarks.perf.part_walls cap "${CARD:-cpu}" "$name" "$1") || cap=$1
  shift
  local rem=$((LIMIT - ($(date +%s) - START) - 15))
  ((cap > rem)) && cap=$rem
  if ((cap < 40)); then
    echo "skip $name ($rem s left)" | tee -a "$R/skipped.txt"; FAILED+=" $name(skipped)"; return
  fi
  echo "== $name (cap $cap s) $(date -u +%T)"
  local t0=$(date +%s)
  timeout -k 5 "$cap" "$@" > "$R/$name.log" 2>&1
  local rc=$? wall=$(($(date +%s) - t0))
  echo "rc=$rc wall=$wall" >> "$R/$name.log"
  if ((rc == 0)); then
    python3 -m benchmarks.perf.part_walls record "$R/walls.json" "${CARD:-cpu}" "$name" "$wall"
  else
    FAILED+=" $name"
  fi
  tail -25 "$R/$name.log"
  pack
}
TP="python3 -m benchmarks.perf.throughput --backend $BACKEND"
case $STAGE in
A)
  part loop16k 600 $TP --batch "$BATCH" --parts loop,sequential,threaded \
    --sequential-episodes 1 --repeats 1 --out "$R/dev.json"
  part physics16k 240 $TP --batch "$BATCH" --parts physics --repeats 2 --out "$R/dev.json" --merge
  part sweep 330 $TP --parts sweep --out "$R/dev.json" --merge
  ;;
B)
  if [[ $BACKEND == jax ]]; then
    XLA_FLAGS=--xla_gpu_triton_gemm_any=true part triton16k 240 $TP --batch "$BATCH" \
      --parts physics --repeats 2 --out "$R/physics_box_triton.json"
  fi
  part edge16k 240 $TP --batch "$BATCH" --parts physics --repeats 2 --pad-contact edge \
    --out "$R/physics_edge.json"
  # the roofline counts the JAX backend's step: it has nothing to say of Warp's
  [[ $BACKEND == jax ]] && part roofline 120 python3 -m benchmarks.perf.roofline --out "$R/roofline.json"
  ;;
C)
  part replay4k 220 $TP --batch 4096 --parts replay --repeats 1 --out "$R/replay.json"
  part physics_small 250 $TP --batch 256,1024,4096 --parts physics --repeats 2 \
    --out "$R/physics_small.json"
  ;;
esac
pack
echo "done in $(($(date +%s) - START)) s"
[[ -z $FAILED ]] || { echo "perf_suite.sh: parts that failed, ran out of time or were skipped:$FAILED" >&2; exit 1; }
