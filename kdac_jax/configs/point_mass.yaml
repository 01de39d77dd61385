# Small CPU demo: a cheap 2-D reaching task with small networks; learns in about a minute on 2 cores.
env: point_mass
num_envs: 8
total_steps: 20000
episode_length: 50
actor_hidden: [64, 64]
critic_hidden: [64, 64]
num_quantiles: 16
mc_samples: 8
batch_size: 64
warmup_steps: 1000
update_ratio: 0.5
buffer_size: 20000
log_every: 1000
eval_every: 2000
eval_episodes: 16
checkpoint_every: 5000
# 2 of the 16 quantiles clipped throughout: with the defaults (0.1 -> 0.01) K reaches 0 at 4k steps,
# and 1 of 3 seeds then fell back from 46 to 19 (docs/RESULTS.md, point_mass demo)
k_start: 0.125
k_end: 0.125
