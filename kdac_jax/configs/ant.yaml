# Paper Tables II/III, Ant preset, on brax MJX ant.
env: ant
eta: 1.0
k_start: 0.1
k_end: 0.01
k_decay: 0.4
