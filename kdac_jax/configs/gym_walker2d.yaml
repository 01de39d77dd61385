# Paper Tables II/III, Walker2d preset, on gymnasium's Walker2d-v5 stepped on the host:
# one env, one gradient step per transition, gymnasium's own time limit of 1000 steps.
env: gym:Walker2d-v5
num_envs: 1
episode_length: 1000
eta: 1.0
k_start: 0.2
k_end: 0.01
k_decay: 0.1
