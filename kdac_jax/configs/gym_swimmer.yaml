# Paper Tables II/III, Swimmer preset, on gymnasium's Swimmer-v5 stepped on the host:
# one env, one gradient step per transition, gymnasium's own time limit of 1000 steps.
env: gym:Swimmer-v5
num_envs: 1
episode_length: 1000
eta: 0.5
k_start: 0.1
k_end: 0.01
k_decay: 0.4
