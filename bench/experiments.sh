#!/usr/bin/env bash
# The runs behind docs/RESULTS.md (issue: reproduce the paper's experiments), for a GPU machine.
# Per env: KDAC and its no-clip ablation as one program (a sweep over K, 3 seeds each), the no-KL
# ablation (its own program: no Monte-Carlo target), Brax SAC (same seeds, paper settings), and the
# paper's baselines in our trainer (BASELINES, default none: e.g. BASELINES="ddpg td3 sac tqc"),
# 1e6 env steps each; then the plots. Budget: about 9 minutes of H100 time per single-seed 1e6-step KDAC run
# (docs/BENCHMARKS.md), so this is hours, not minutes: on the lent machine, run it in pieces of one
# command each with bench/gpu_piece.sh.
#   bash bench/experiments.sh [envs...] (default: ant halfcheetah walker2d)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-runs/experiments}
steps=${STEPS:-1000000}
seeds=${SEEDS:-3}
baselines=${BASELINES:-}
for env in ${*:-ant halfcheetah walker2d}; do
  common=(--env "$env" --total_steps "$steps" --num_seeds "$seeds" --output_dir "$out" --no_progress)
  # the preset's K schedule (walker2d's starts at 0.2) and K = 0, as the sweep's two settings
  k=$(python -c "from kdac_jax.config import make_config as m; c = m({'env': '$env'}); print(f'{c.k_start:g}/{c.k_end:g}')")
  python train.py "${common[@]}" --run_name "$env-kdac" --sweep "k_start/k_end=$k,0/0"
  python train.py "${common[@]}" --run_name "$env-nokl" --kl_regularization false
  (cd bench && python brax_sac_run.py --env "$env" --seeds "$(seq -s, 0 $((seeds - 1)))" \
     --total_steps "$steps" --out_dir "../$out/$env-sac")
  groups=()
  for algorithm in $baselines; do
    python train.py "${common[@]}" --run_name "$env-$algorithm" --algorithm "$algorithm"
    groups+=(--group "$algorithm=$out/$env-$algorithm")
  done
  python -m kdac_jax.plots --group "KDAC=$out/$env-kdac/sweep/k_start=${k%/*}_k_end=${k#*/}" \
    --group "no clip=$out/$env-kdac/sweep/k_start=0_k_end=0" --group "no KL=$out/$env-nokl" \
    --group "Brax SAC=$out/$env-sac" "${groups[@]}" --out "$out/$env-plots"
done
