#!/usr/bin/env bash
# Why KDAC did or did not learn MJX ant: reduced runs that fit a CPU (16 envs, N 25, n 10, 4 gradient
# steps per vectorised step, 2e5 env steps, eval every 2e4), one variant per argument, everything else
# the ant preset. Each variant is one train.py run with SEEDS vmapped seeds; brax_sac is Brax's own SAC
# at the same env, envs, batch, update ratio and steps.
#   SEEDS=3 bash bench/diagnose_ant.sh OUT_DIR kdac no_kl online_noise brax_sac
# Environment: SEEDS (1), STEPS (200000), ENV (ant), EXTRA (flags added to every KDAC variant).
# Logs: OUT_DIR/<variant>/metrics.jsonl with eval/episode_return (mean over seeds) and
# eval/episode_return/seed_<i>; docs/RESULTS.md says which variants were run with which seeds.
set -euo pipefail
out=${1:?usage: diagnose_ant.sh OUT_DIR VARIANT...}; shift
seeds=${SEEDS:-1} steps=${STEPS:-200000} env=${ENV:-ant}
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1
reduced=(--env "$env" --num_envs 16 --update_ratio 0.25
         --total_steps "$steps" --eval_every 20000 --log_every 10000 --num_seeds "$seeds")
for variant in "$@"; do
  sizes=(--num_quantiles 25 --mc_samples 10)  # KDAC's reduced sizes; a baseline takes those it reads
  case $variant in
    kdac) flags=() ;;                                              # the preset, reduced
    no_kl) flags=(--kl_regularization false) ;;                    # no Monte-Carlo target
    no_clip) flags=(--k_start 0 --k_end 0) ;;                      # K = 0 throughout
    k_end04) flags=(--k_end 0.04) ;;                               # K never reaches 0 (N 25)
    clip20) flags=(--k_start 0.2 --k_end 0.2) ;;                   # 5 of 25 clipped throughout
    noise) flags=(--explore_noise 0.1) ;;                          # target actor + noise
    online) flags=(--act_with online) ;;                           # online actor, no noise
    online_noise) flags=(--act_with online --explore_noise 0.1) ;; # DDPG/TD3-style acting
    eta01) flags=(--eta 0.1) ;;
    eta5) flags=(--eta 5) ;;
    smooth) flags=(--eta 0.1 --mc_noise_std 0.2 --act_with online --explore_noise 0.1) ;;  # TD3-like
    n100) flags=(--num_quantiles 100) ;;                           # K >= 1 throughout
    ratio1) flags=(--update_ratio 1) ;;                            # 16 gradient steps per step
    one_env) flags=(--num_envs 1 --update_ratio 1) ;;              # the paper's regime
    critic_ln) flags=(--critic_layer_norm true) ;;                # LayerNorm in the critic
    ln) flags=(--critic_layer_norm true --actor_layer_norm true) ;;
    actor_lr1e4) flags=(--actor_lr 1e-4) ;;
    monotone) flags=(--quantile_head monotone) ;;                  # no sorts (speed option)
    bf16) flags=(--matmul_dtype bfloat16) ;;                       # bf16 products (speed option)
    ddpg|td3|sac) flags=(--algorithm "$variant"); sizes=() ;;       # the baselines, same trainer
    tqc|sdpg) flags=(--algorithm "$variant"); sizes=(--num_quantiles 25) ;;
    brax_sac)
      python bench/brax_sac_run.py --env "$env" --seeds "$(seq -s, 0 $((seeds - 1)))" \
        --total_steps "$steps" --num_envs 16 --updates_per_env_step 4 --num_evals $((steps / 20000 + 1)) \
        --eval_episodes 10 --warmup_steps 10000 --out_dir "$out/brax_sac"
      continue ;;
    *) echo "unknown variant $variant" >&2; exit 2 ;;
  esac
  python train.py "${reduced[@]}" "${sizes[@]}" "${flags[@]}" ${EXTRA:-} --output_dir "$out" --run_name "$variant" \
    --no_progress 2>&1 | grep --line-buffered -v -i -e warning -e 'warn(' -e 'import warp'
done
