# Adam on the exact marginal likelihood. Every default (lr, max_iter, min_iter, window, tol,
# seed, device, progress, checkpoint_every, warm_start_points, warm_start_max_iter, init) is
# napas_gpt.gp.train.TrainConfig, stored as train/base_adam by napas_gpt.config.register_all.
# Override on the command line, e.g. train.device=cuda train.warm_start_points=0
# train.init=default (gpytorch's default start, no FFT period: the ablation's sensitivity check)
# (timings of the warm-start variants: docs/benchmarks.md)
defaults:
  - base_adam
  - _self_
