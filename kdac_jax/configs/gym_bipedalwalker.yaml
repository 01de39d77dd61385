# Paper Tables II/III, BipedalWalker preset, on gymnasium's BipedalWalker-v3 stepped on the host:
# one env, one gradient step per transition, gymnasium's own time limit of 1600 steps.
env: gym:BipedalWalker-v3
num_envs: 1
episode_length: 1600
eta: 0.5
k_start: 0.1
k_end: 0.01
k_decay: 0.1
