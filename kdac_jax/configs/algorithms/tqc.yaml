# A stochastic actor with no target copy: it acts by sampling the online policy.
algorithm: tqc
act_with: online
