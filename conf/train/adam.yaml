lr: 0.05
max_iter: 150          # Adam iterations on the full training set (~1.2 s each at N=3600 on 2 cores); converges in ~60
min_iter: 15
window: 10             # converged when the NLL/N improved by < tol over `window` iterations
tol: 2.0e-4
seed: 0
device: cpu            # or cuda
progress: true
checkpoint_every: 10
warm_start_points: 1000   # first optimise on a random subset this large (0 = off), then on all
warm_start_max_iter: 200
