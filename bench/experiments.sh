#!/usr/bin/env bash
# The runs behind docs/RESULTS.md (issue: reproduce the paper's experiments), for a GPU machine.
# Per env: KDAC, its no-KL and no-clip ablations (3 seeds vmapped in one program each) and Brax SAC
# (same seeds, paper settings), 1e6 env steps; then the plots. Budget: roughly 12 minutes of H100 time
# per single-seed 1e6-step KDAC run at the measured 1,668 updates/s, so this is hours, not minutes.
#   bash bench/experiments.sh [envs...] (default: ant halfcheetah walker2d)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${OUT:-runs/experiments}
steps=${STEPS:-1000000}
seeds=${SEEDS:-3}
for env in ${*:-ant halfcheetah walker2d}; do
  common=(--env "$env" --total_steps "$steps" --num_seeds "$seeds" --output_dir "$out" --no_progress)
  python train.py "${common[@]}" --run_name "$env-kdac"
  python train.py "${common[@]}" --run_name "$env-nokl" --kl_regularization false
  python train.py "${common[@]}" --run_name "$env-noclip" --k_start 0 --k_end 0
  (cd bench && python brax_sac_run.py --env "$env" --seeds "$(seq -s, 0 $((seeds - 1)))" \
     --total_steps "$steps" --out_dir "../$out/$env-sac")
  python -m kdac_jax.plots --group "KDAC=$out/$env-kdac" --group "no KL=$out/$env-nokl" \
    --group "no clip=$out/$env-noclip" --group "Brax SAC=$out/$env-sac" --out "$out/$env-plots"
done
