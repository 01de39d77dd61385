#!/usr/bin/env bash
# The GPU measurements of docs/BENCHMARKS.md, one section per argument (all by default), each with its
# own time limit so one slow section cannot take the others down, and all of them together inside
# BUDGET_S seconds (default 540: one GPU command): a section is cut to what is left, and skipped when
# under 30 s is left. Each section writes its JSON as it ends. Results: bench/results, or on the device
# one $OUT/gpu_suite.tar of them all, repacked after each section (bench/gpu_out.sh says why).
#   bash bench/gpu_suite.sh env kdac_sac_64 kdac_sac_1024
#   bash bench/gpu_suite.sh lease    # what every lease starts with: the same-lease speed table
set -u
deadline=$(( $(date +%s) + ${BUDGET_S:-540} ))
# the limit a section may take: its own, cut to what is left of BUDGET_S (0: skip it)
budget() { local left=$(( deadline - $(date +%s) )); if [ "$left" -lt 30 ]; then echo 0; elif [ "$1" -lt "$left" ]; then echo "$1"; else echo "$left"; fi; }
. "$(dirname "$0")/gpu_out.sh" gpu_suite bench/results  # on the device: one $OUT/gpu_suite.tar
cd "$(dirname "$0")"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
# starts section NAME: sets `limit` to its own LIMIT cut to the budget, or says it is skipped (status 1)
section() { limit=$(budget "$2"); [ "$limit" -gt 0 ] || { echo "== $1 skipped: the suite's BUDGET_S is spent"; return 1; }
  echo "== $1 (limit ${limit} s)"; }
run() { local name=$1 limit; section "$name" "$2" || return 0; shift 2
  timeout "$limit" python "$@" --out "$out/$name.json" 2>&1 | grep --line-buffered -v -e Warning -e warn -e 'import warp' -e mujoco_warp; }
# a timed run of the real trainer (train.py); its log and summary are copied to $out/<name>.*
train_run() { local name=$1 limit; section "$name" "$2" || return 0; shift 2
  local dir=/tmp/kdac_runs/$name; rm -rf "$dir"
  (cd .. && timeout "$limit" python train.py "$@" --output_dir /tmp/kdac_runs --run_name "$name" --no_progress 2>&1 | grep --line-buffered -v -e Warning -e warn -e 'import warp' -e mujoco_warp)
  for f in metrics.jsonl summary.json config.yaml; do cp "$dir/$f" "$out/$name.$f" 2>/dev/null; done; }
sections=${*:-env kdac_sac_64 kdac_sac_1024}
# lease: the default chunk and Brax SAC beside it, bfloat16 products (the one option that sped the chunk
# up, 2026-12-21), what no lease has measured yet (the SAC sweep, the Pallas kernel's GPU test), then
# the options already timed once and the update-only variants: what a budget cuts short is the last
sections=${sections//lease/kdac_64 sac_64 bf16_64 sweep_sac pallas_tests pallas_bf16_64 monotone_64 pallas_64 flat_64 update}
for s in $sections; do
  case $s in
    env) run env 240 env_throughput.py --envs ant,halfcheetah,walker2d --num_envs 64,1024,4096 --steps 200 ;;
    env_ant) run env_ant 150 env_throughput.py --envs ant --num_envs 64,1024,4096 --steps 500 ;;
    kdac_sac_64) run kdac_sac_64 420 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 15 ;;
    kdac_sac_1024) run kdac_sac_1024 200 train_throughput.py --env ant --num_envs 1024 --updates_per_env_step 16 --chunk_env_steps 100 --seconds 15 --sac_epoch_vec_steps 100 ;;
    update) run update 260 update_variants.py --updates 1000 ;;  # update only, paper sizes, fp32 + bf16 target
    seeds) for n in 1 3 5; do run "seeds_$n" 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac --num_seeds "$n"; done ;;  # per-agent rate
    sweep_sac) run sac_one_64 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos sac  # M agents in one program against M runs:
      run sac_sweep9_64 200 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos sac --num_seeds 3 --sweep "actor_lr/critic_lr=1e-4/1e-4,3e-4/3e-4,1e-3/1e-3" ;;  # 3 rates x 3 seeds
    sweep_clip) run sweep_clip 200 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac --num_seeds 3 --sweep "k_start/k_end=0.1/0.01,0/0" ;;  # KDAC + no-clip, 6 agents
    sort_kernel) run sort_kernel 150 sort_kernel.py ;;  # the CUDA row sort: same results as jnp.sort, then its time
    fused_target) run fused_target 150 fused_target.py ;;  # the fused target kernel: same results as XLA, then its time
    fused_64) run fused_64 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac --set target_kernel=cuda ;;
    gpu_tests) echo "== gpu_tests"; (cd .. && timeout 240 python -m pytest -q -p no:cacheprovider tests/test_fused_target.py tests/test_cuda_sort.py 2>&1 | tail -n 30 | tee "$out/gpu_tests.log") ;;  # the tests that run only on a CUDA GPU
    profile_scopes) for v in free:target_kernel=xla fused:target_kernel=cuda; do  # kernels by named scope: command buffers off, so each kernel names its HLO op
        XLA_FLAGS="--xla_gpu_enable_command_buffer=" run "profile_${v%%:*}" 200 profile_update.py --seconds 6 --label "${v%%:*}" --set "${v#*:}"; done ;;
    cuda_sort_64) run cuda_sort_64 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac --set sort_kernel=cuda ;;
    bf16_64) run bf16_64 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac --set matmul_dtype=bfloat16 ;;  # every product in bf16
    monotone_64) run monotone_64 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac --set quantile_head=monotone ;;  # no sorts
    algos_64) run algos_64 560 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 8 --algos kdac,ddpg,td3,sac,tqc,sdpg,brax_sac --sac_epoch_vec_steps 50 ;;  # the paper's Fig. 6, same trainer
    pallas_64) run pallas_64 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac --set target_mlp=pallas ;;  # the target pass as one Pallas kernel
    pallas_bf16_64) run pallas_bf16_64 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac --set target_mlp=pallas target_dtype=bfloat16 ;;
    pallas_tests) section pallas_tests 180 || continue  # the kernel compiled by Triton, against XLA; -v names each test as it starts
        (cd .. && start=$(date +%s)
        timeout "$limit" python -m pytest -v -p no:cacheprovider tests/test_pallas_target.py -k compiled_kernel_equals_xla_on_the_gpu 2>&1 | tail -n 40
        echo "pytest exit code ${PIPESTATUS[0]} (124: its ${limit} s limit) after $(( $(date +%s) - start )) s") | tee "$out/pallas_tests.log" ;;
    flat_64) run flat_64 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac --set flat_optimizer=true ;;  # Adam and Polyak over one flat buffer per network
    kdac_64) run kdac_64 150 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --seconds 10 --algos kdac ;;
    sac_64) run sac_64 280 train_throughput.py --env ant --num_envs 64 --updates_per_env_step 64 --sac_epoch_vec_steps 50 --algos brax_sac ;;
    env_walker) run env_walker 100 env_throughput.py --envs walker2d --num_envs 64,1024,4096 --steps 200 ;;
    scaling) n=$(python -c 'import jax; print(jax.local_device_count())')
      for d in 1 2 4 8; do [ "$d" -le "$n" ] && run "scaling_$d" 200 train_throughput.py --env ant --num_envs 4096 --updates_per_env_step 16 --batch_size 4096 --chunk_env_steps 20 --seconds 15 --algos kdac --num_devices "$d"; done ;;
    ant_1e6) train_run ant_1e6 590 --env ant --num_envs 64 --total_steps 1000000 ;;  # paper settings
    gym_halfcheetah) train_run gym_halfcheetah 400 --env gym:HalfCheetah-v5 --total_steps ${GYM_STEPS:-100000} --eval_every 25000 ;;
    *) echo "unknown section $s" ;;
  esac
  pack
done
