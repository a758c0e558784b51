#!/usr/bin/env bash
# Runs a long command on a device machine across several calls of at most 10 minutes each.
#
#   bash benchmarks/perf/detached.sh start WORK CMD [ARGS...]
#       starts CMD in its own process session, so it outlives the call that started it and
#       runs until the machine goes back; its output goes to WORK/detached.log and its exit
#       status to WORK/detached.rc. CMD should write what must come back under WORK/out.
#   bash benchmarks/perf/detached.sh wait WORK SECONDS OUT
#       waits until CMD has ended or SECONDS have passed, printing the log's lines not shown by an
#       earlier wait, then packs WORK/out into OUT/out.tar.gz (in 15 MiB parts out.tar.gz.part-aa,
#       -ab... when larger) and copies the log to OUT/detached.log (a device call returns at most
#       8 files, each under 16 MiB). Exits 0 once CMD has ended with status 0,
#       3 while it still runs, and CMD's status if it failed.
#
# A warm machine keeps WORK (for example under /tmp) between calls that follow each other
# within its idle time, so a run is one `start` call followed by `wait` calls back to back.
set -euo pipefail
verb=${1:-} work=${2:-}
if [ -z "$verb" ] || [ -z "$work" ]; then
  echo "usage: detached.sh start WORK CMD... | detached.sh wait WORK SECONDS OUT" >&2
  exit 2
fi
log=$work/detached.log rc=$work/detached.rc
case "$verb" in
  start)
    shift 2
    if [ $# -eq 0 ]; then echo "detached.sh start: no command given" >&2; exit 2; fi
    mkdir -p "$work/out"
    if [ -f "$work/detached.pid" ] && [ ! -f "$rc" ] \
        && kill -0 "$(cat "$work/detached.pid")" 2>/dev/null; then
      echo "detached.sh start: a command already runs in $work (pid $(cat "$work/detached.pid"))" >&2
      exit 2
    fi
    rm -f "$rc" "$work/detached.shown"
    : > "$log"
    # shellcheck disable=SC2016
    setsid bash -c 'log=$0 base=$1; shift; status=0; "$@" >>"$log" 2>&1 || status=$?
      echo "$status" >"$base.rc.tmp"; mv "$base.rc.tmp" "$base.rc"' \
      "$log" "$work/detached" "$@" < /dev/null > /dev/null 2>&1 &
    echo $! > "$work/detached.pid"
    echo "started pid $! in $work: $*"
    ;;
  wait)
    seconds=${3:-} out=${4:-}
    if ! [[ "$seconds" =~ ^[0-9]+$ ]] || [ -z "$out" ]; then
      echo "detached.sh wait: SECONDS (a whole number) and OUT are required" >&2
      exit 2
    fi
    [ -f "$log" ] || { echo "detached.sh wait: nothing was started in $work" >&2; exit 2; }
    mkdir -p "$out"
    shown=$(cat "$work/detached.shown" 2>/dev/null || echo 0) end=$((SECONDS + seconds))
    while :; do
      lines=$(wc -l < "$log")
      if [ "$lines" -gt "$shown" ]; then sed -n "$((shown + 1)),${lines}p" "$log"; shown=$lines; fi
      if [ -f "$rc" ] || [ "$SECONDS" -ge "$end" ]; then break; fi
      sleep 5
    done
    sed -n "$((shown + 1)),\$p" "$log"
    wc -l < "$log" > "$work/detached.shown"
    rm -f "$out"/out.tar.gz*
    tar -czf "$out/out.tar.gz" -C "$work" out
    # A file comes back only under 16 MiB: a larger pack comes back in 15 MiB parts
    # (join them with cat out.tar.gz.part-* > out.tar.gz).
    if [ "$(stat -c %s "$out/out.tar.gz")" -gt $((15 * 1024 * 1024)) ]; then
      split -b 15M "$out/out.tar.gz" "$out/out.tar.gz.part-" && rm "$out/out.tar.gz"
    fi
    cp "$log" "$out/detached.log"
    if [ -f "$rc" ]; then
      status=$(cat "$rc")
      echo "== detached command ended with status $status"
      exit "$status"
    fi
    echo "== still running after ${seconds} s"
    exit 3
    ;;
  *)
    echo "detached.sh: unknown verb $verb (start or wait)" >&2
    exit 2
    ;;
esac
