# The paper's baselines explore with N(0, 0.1) noise on the online actor (its Table II).
algorithm: ddpg
act_with: online
explore_noise: 0.1
