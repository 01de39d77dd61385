# Paper Tables II/III, Ant preset, on gymnasium's Ant-v5 stepped on the host:
# one env, one gradient step per transition, gymnasium's own time limit of 1000 steps.
env: gym:Ant-v5
num_envs: 1
episode_length: 1000
eta: 1.0
k_start: 0.1
k_end: 0.01
k_decay: 0.4
