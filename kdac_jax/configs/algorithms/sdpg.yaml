# The paper's baselines explore with N(0, 0.1) noise on the online actor (its Table II); SDPG
# draws num_quantiles = 200 return samples per state-action ("200 atoms for every distributional
# method"), the default.
algorithm: sdpg
act_with: online
explore_noise: 0.1
