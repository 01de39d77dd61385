# Paper Tables II/III, Walker2d preset, on brax MJX walker2d.
env: walker2d
eta: 1.0
k_start: 0.2
k_end: 0.01
k_decay: 0.1
