# Adam on the exact marginal likelihood. Every default (lr, max_iter, min_iter, window, tol,
# seed, device, progress, checkpoint_every, warm_start_points, warm_start_max_iter) is
# napas_gpt.gp.train.TrainConfig, stored as train/base_adam by napas_gpt.config.register_all.
# Override on the command line, e.g. train.device=cuda train.warm_start_points=0
# (measured: max_iter Adam steps of ~1.2-2 s each at N=3600 on 2 cores, converging in ~25;
# warm_start_points [1000, 2000] vs [1000] at N=3600: 56 s vs 109 s)
defaults:
  - base_adam
  - _self_
