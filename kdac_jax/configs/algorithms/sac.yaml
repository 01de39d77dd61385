# A stochastic actor with no target copy: it acts by sampling the online policy.
algorithm: sac
act_with: online
