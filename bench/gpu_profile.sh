#!/usr/bin/env bash
# Profiles of one training chunk (bench/profile_update.py) for code and compiler variants, one process
# each, side by side on one machine. BASE=<dir> adds the same profile of another checkout (e.g. a git
# worktree of an earlier commit) as the baseline. Results: $OUT (or bench/results).
#   BASE=.bench_base bash bench/gpu_profile.sh
set -u
out=${OUT:-bench/results}
root=$(cd "$(dirname "$0")/.." && pwd)
mkdir -p "$out"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAX_COMPILATION_CACHE_DIR=/tmp/kdac_jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0
args=${ARGS:-"--env ant --num_envs 64 --updates_per_env_step 64 --chunk_env_steps 20 --seconds 8"}
quiet() { grep -v -e Warning -e warn -e 'import warp' -e mujoco_warp; }
profile() {  # label, code root, extra args...
  local label=$1 code=$2; shift 2
  echo "== $label"
  (cd "$code/bench" && PYTHONPATH="$code:${PYTHONPATH:-}" timeout 200 python "$root/bench/profile_update.py" \
     $args --label "$label" --out "$out/profile_$label.json" "$@" 2>&1 | quiet)
}
[ -n "${BASE:-}" ] && profile base "$(cd "$BASE" && pwd)"
profile current "$root"
profile current_bf16 "$root" --set target_dtype=bfloat16
XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
  profile current_cmdbuf "$root"
