# Subset of Regressors (paper Section 4) on M inducing points (a training subset or, with
# selection: sgpr, SGPR-optimised locations), with the exact model's hyperparameters.
# python scripts/train.py model=sr model.selection=random_best_of model.num_inducing=200
name: sr
num_inducing: 200
# Inducing points: sgpr (SGPR-optimised locations; best, ~2 min at N=3600) | random_best_of
# (the paper's best of n_candidates random subsets, scored on the selection split) |
# greedy (pivoted Cholesky) | kmeans. Full twin data, M=200, exact BFR 87.39 %:
# sgpr 87.21, random_best_of 86.17, greedy 85.95, kmeans 85.85 (main job, 2026-12-14).
selection: sgpr
n_candidates: 1000         # random_best_of: random subsets tried
top_k: 5                   # random_best_of: best screened subsets re-fitted stably
train_hypers: false        # false: the exact model's hyperparameters (paper); true: SR evidence
sr_iter: 100               # Adam steps on the SR marginal likelihood (train_hypers: true)
sr_lr: 0.01
sgpr_iter: 300             # selection: sgpr only
lr: 0.01
sgpr_init: kmeans
exact_checkpoint: null     # model.pt of an exact run on the same data/split; null: train here
selection_points: 1000     # selection split: leftover training-repetition points
seed: null                 # null: data.seed
clamp_factor: 5.0          # exported |output| bound = clamp_factor * max |y_train|
domain_margin: 0.25        # out-of-domain box: training min/max widened by this many RBF lengthscales per input
