# Paper Tables II/III, HalfCheetah preset, on brax MJX halfcheetah.
env: halfcheetah
eta: 0.5
k_start: 0.1
k_end: 0.01
k_decay: 0.4
