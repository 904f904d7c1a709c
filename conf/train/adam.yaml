lr: 0.05
max_iter: 60           # Adam iterations on the full training set (each ~1.3 s at N=3600 on 2 cores)
min_iter: 15
window: 10             # converged when the NLL/N improved by < tol over `window` iterations
tol: 2.0e-4
seed: 0
device: cpu            # or cuda
progress: true
checkpoint_every: 10
warm_start_points: 1000   # first optimise on a random subset this large (0 = off), then on all
warm_start_max_iter: 200
