lr: 0.05
max_iter: 150          # Adam iterations on the full training set (~1.2-2 s each at N=3600 on 2 cores); converges in ~25
min_iter: 15
window: 10             # converged when the NLL/N improved by < tol over `window` iterations
tol: 2.0e-4
seed: 0
device: cpu            # or cuda
progress: true
checkpoint_every: 10
warm_start_points: [1000, 2000]   # nested warm-start subsets (0 = off), then all points; N=3600: 56 s vs 109 s with [1000]
warm_start_max_iter: 200
