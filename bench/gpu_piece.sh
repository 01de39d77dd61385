#!/usr/bin/env bash
# One piece of a train.py run longer than one GPU command. The first call starts the run NAME under
# /tmp/kdac_runs; a later call on the same held machine (whose /tmp survives between calls) resumes it.
# After LIMIT seconds the run gets SIGTERM, which saves a checkpoint of its last logged chunk, so the
# next piece loses at most one chunk. The run's metrics.jsonl, config.yaml and summary.json are copied
# to $OUT/NAME/ every 20 s and at the end, so a command cut off by its own limit still returns them.
#   bash bench/gpu_piece.sh ant_kdac 280 --env ant --num_envs 64 --num_seeds 3   # first piece
#   bash bench/gpu_piece.sh ant_kdac 280                                         # the next ones
# The compiled programs are cached in /tmp/kdac_cache, so a resumed piece skips most of the compile.
set -u
name=${1:?usage: gpu_piece.sh NAME LIMIT_S [train.py flags, first piece only]} limit=${2:?LIMIT_S}
shift 2
runs=/tmp/kdac_runs dir=/tmp/kdac_runs/$name out=${OUT:-bench/results}/$name
mkdir -p "$runs" "$out"
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
copy() { for f in metrics.jsonl config.yaml summary.json; do [ -f "$dir/$f" ] && cp "$dir/$f" "$out/"; done; }
if [ -f "$dir/config.yaml" ]; then
  [ $# -eq 0 ] || { echo "$dir exists: it is resumed, so pass no train.py flags" >&2; exit 2; }
  args=(--resume "$dir")
else
  args=("$@" --output_dir "$runs" --run_name "$name")
fi
(while sleep 20; do copy; done) &
copier=$!
start=$(date +%s)
timeout -s TERM -k 60 "$limit" python train.py "${args[@]}" --no_progress \
  --compilation_cache_dir /tmp/kdac_cache 2>&1 | grep --line-buffered -v -i -e warn -e 'import warp' -e mujoco_warp
kill "$copier" 2>/dev/null
copy
echo "$name: piece of $(( $(date +%s) - start )) s; last record at env step" \
  "$(tail -n 1 "$dir/metrics.jsonl" 2>/dev/null | python -c 'import json,sys; print(json.loads(sys.stdin.read() or "{}").get("env_steps"))')"
