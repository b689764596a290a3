#!/usr/bin/env bash
# Run benchmarks on the GPU machine, each under its own time limit, logs and result tables to $OUT.
# Usage (device run, after `source bench/device_prelude.sh`): bash bench/gpu_run.sh "kinematics:90" "ik:150 --x"
# Each argument is "[VAR=value ]<module>:<seconds> [args...]" for `python -m bench.<module>`;
# XLA_EXTRA=--one_xla_flag appends that flag to XLA_FLAGS for that module only (repeat it for more flags).
# SNAP=<dir> (relative to the repo) runs that module against the jaxmotion in <dir> (bench/snap_run.py):
# an A/B against an earlier commit, `git archive <commit> jaxmotion jaxmotion_kernels | tar -x -C
# .snap/<name>` (the git-ignored .snap/ then travels with `carry`).
# GPU_RUN_PARALLEL=1 runs the other modules first, in turn, then starts every bench.motion_gen at once
# (they compile side by side, then time one at a time: `take_turn`), each logging to its own file,
# appended to log.txt at the end.
# The device brings back only a few files, so the benchmarks write into a scratch folder and, after
# each module, everything they wrote is packed into $OUT/results_<tag>.tgz (tag: $GPU_RUN_TAG).
set -u
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
RAW="${TMPDIR:-/tmp}/bench_raw"; mkdir -p "$RAW"
TAG="${GPU_RUN_TAG:-run}"
export JAXMOTION_COMMIT="${JAXMOTION_COMMIT:-$(cat bench/.commit 2>/dev/null || echo unknown)}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >> "$OUT/log.txt" 2>&1
# XLA's GPU compile of programs with many tiny dots (FK) spends minutes autotuning and compiling a
# Triton GEMM per dot; use cuBLAS without autotuning unless GPU_XLA_FLAGS says otherwise (checked first:
# an unknown flag would abort every benchmark)
GPU_XLA_FLAGS="${GPU_XLA_FLAGS---xla_gpu_autotune_level=0 --xla_gpu_enable_triton_gemm=false}"
if [ -n "$GPU_XLA_FLAGS" ] && XLA_FLAGS="${XLA_FLAGS:-} $GPU_XLA_FLAGS" python -c "import jax, jax.numpy as jnp; (jnp.ones((64, 3, 3)) @ jnp.ones((3, 3))).block_until_ready()" >> "$OUT/log.txt" 2>&1; then
  export XLA_FLAGS="${XLA_FLAGS:-} $GPU_XLA_FLAGS"
fi
# Extra compile flags, checked alone so an image that does not know one keeps the flags above. None by
# default: the jax 0.11.2 image's XLA does not know --xla_gpu_enable_llvm_module_compilation_parallelism
# (bench/results/loop_latency_compile.md)
GPU_COMPILE_FLAGS="${GPU_COMPILE_FLAGS-}"
if [ -n "$GPU_COMPILE_FLAGS" ] && XLA_FLAGS="${XLA_FLAGS:-} $GPU_COMPILE_FLAGS" python -c "import jax, jax.numpy as jnp; jnp.ones(3).sum().block_until_ready()" >> "$OUT/log.txt" 2>&1; then
  export XLA_FLAGS="${XLA_FLAGS:-} $GPU_COMPILE_FLAGS"
fi
echo "XLA_FLAGS=${XLA_FLAGS:-}" >> "$OUT/log.txt"
# jax's persistent compile cache: a program compiled in an earlier call of the session (same commit,
# image and flags) loads in seconds instead of compiling for minutes. JCACHE_IN names a folder of
# entries carried in (unpack an earlier call's $OUT/jcache.tgz there); JCACHE=0 turns it off. A
# benchmark whose compile times are the result runs with JAX_ENABLE_COMPILATION_CACHE=false.
JC="${TMPDIR:-/tmp}/jax_cache"
if [ "${JCACHE:-1}" != 0 ]; then
  mkdir -p "$JC"
  if [ -n "${JCACHE_IN:-}" ] && [ -d "$JCACHE_IN" ]; then cp -r "$JCACHE_IN"/. "$JC"/; fi
  echo "compile cache: $JC, $(ls "$JC" | wc -l) entries carried in" >> "$OUT/log.txt"
  export JAX_COMPILATION_CACHE_DIR="$JC" JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=5
fi
# one module: its spec, the log it appends to
run_one() {
  local spec="$1" log="$2" envs=() head rest mod secs extra t0 e
  while [[ "$spec" =~ ^[A-Z_]+=[^\ ]+\  ]]; do envs+=("${spec%% *}"); spec="${spec#* }"; done
  head="${spec%% *}"; rest=""; [ "$head" != "$spec" ] && rest="${spec#* }"
  mod="${head%%:*}"; secs="${head##*:}"
  echo "=== bench.$mod ($secs s) ${envs[*]:-} $rest $(date -u +%T)" | tee -a "$log"
  t0=$(date +%s)
  extra=""
  local launch=(-m "bench.$mod")
  for e in "${envs[@]}"; do
    [[ "$e" == XLA_EXTRA=* ]] && extra="$extra ${e#XLA_EXTRA=}"
    [[ "$e" == SNAP=* ]] && launch=(bench/snap_run.py "${e#SNAP=}" "$mod")
  done
  # shellcheck disable=SC2086
  env "${envs[@]}" XLA_FLAGS="${XLA_FLAGS:-} $extra" OUT="$RAW" timeout --signal=INT --kill-after=10 "$secs" python "${launch[@]}" $rest >> "$log" 2>&1
  echo "=== bench.$mod rc=$? in $(( $(date +%s) - t0 )) s" | tee -a "$log"
}
pack() {
  tar czf "$OUT/results_$TAG.tgz" -C "$RAW" . 2>/dev/null
  if [ "${JCACHE:-1}" != 0 ]; then  # what comes back is at most 16 MiB a file
    tar czf "$OUT/jcache.tgz" -C "$JC" . 2>/dev/null
    [ "$(du -m "$OUT/jcache.tgz" | cut -f1)" -lt 15 ] || { rm -f "$OUT/jcache.tgz"; echo "compile cache over 15 MiB: not brought back" >> "$OUT/log.txt"; }
  fi
}
if [ "${GPU_RUN_PARALLEL:-0}" = 1 ]; then
  # the other modules first, one after another (their timings keep the machine to themselves); then
  # every bench.motion_gen at once: they compile side by side, then (take_turn) time one at a time
  par=()
  for spec in "$@"; do
    s="$spec"; while [[ "$s" =~ ^[A-Z_]+=[^\ ]+\  ]]; do s="${s#* }"; done
    if [[ "$s" == motion_gen:* ]]; then par+=("$spec"); else run_one "$spec" "$OUT/log.txt"; pack; fi
  done
  export JAXMOTION_BENCH_TURNS="$RAW/turns_$$:${#par[@]}"
  i=0
  for spec in "${par[@]}"; do i=$((i + 1)); run_one "$spec" "$OUT/log_$i.txt" & done
  wait
  for f in "$OUT"/log_*.txt; do cat "$f" >> "$OUT/log.txt"; rm -f "$f"; done
  pack
else
  for spec in "$@"; do run_one "$spec" "$OUT/log.txt"; pack; done
fi
