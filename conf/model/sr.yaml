# Subset of Regressors (paper Section 4) on M = num_inducing inducing points (a training
# subset or, with selection: sgpr, SGPR-optimised locations), with the exact model's
# hyperparameters (train_hypers: false, the paper's way) or the SR evidence's (true).
# Every other key and its default: napas_gpt.gp.config.ModelConfig (model/base_model).
# Inducing points: sgpr (SGPR-optimised locations; the best on the twin, docs/benchmarks.md)
# | random_best_of (the paper's best of n_candidates random subsets, scored on the
# selection split) | greedy (pivoted Cholesky) | kmeans.
#   python scripts/train.py model=sr model.selection=random_best_of model.num_inducing=200
defaults:
  - base_model
  - _self_
name: sr
