#!/usr/bin/env bash
# Run benchmarks on the GPU machine, each under its own time limit, logs and result tables to $OUT.
# Usage (device run, after `source bench/device_prelude.sh`): bash bench/gpu_run.sh "kinematics:90" "ik:150 --x"
# Each argument is "<module>:<seconds> [args...]" for `python -m bench.<module>`.
# The device brings back only a few files, so the benchmarks write into a scratch folder and, after
# each module, everything they wrote is packed into $OUT/results_<tag>.tgz (tag: $GPU_RUN_TAG).
set -u
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
RAW="${TMPDIR:-/tmp}/bench_raw"; mkdir -p "$RAW"
TAG="${GPU_RUN_TAG:-run}"
export JAXMOTION_COMMIT="${JAXMOTION_COMMIT:-$(cat bench/.commit 2>/dev/null || echo unknown)}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >> "$OUT/log.txt" 2>&1
for spec in "$@"; do
  head="${spec%% *}"; rest=""; [ "$head" != "$spec" ] && rest="${spec#* }"
  mod="${head%%:*}"; secs="${head##*:}"
  echo "=== bench.$mod ($secs s) $rest $(date -u +%T)" | tee -a "$OUT/log.txt"
  t0=$(date +%s)
  # shellcheck disable=SC2086
  OUT="$RAW" timeout --signal=INT --kill-after=10 "$secs" python -m "bench.$mod" $rest >> "$OUT/log.txt" 2>&1
  echo "=== bench.$mod rc=$? in $(( $(date +%s) - t0 )) s" | tee -a "$OUT/log.txt"
  tar czf "$OUT/results_$TAG.tgz" -C "$RAW" . 2>/dev/null
done
