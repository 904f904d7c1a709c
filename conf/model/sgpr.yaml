# SGPR (Titsias' collapsed bound, gpytorch InducingPointKernel): inducing locations and
# hyperparameters learned with Adam, started from the exact model; exported as its mean.
name: sgpr
num_inducing: 200
selection: sgpr            # start points: sgpr = sgpr_init; or random_best_of | greedy | kmeans
sgpr_init: kmeans
sgpr_iter: 300
lr: 0.01
n_candidates: 1000
top_k: 5
exact_checkpoint: null
selection_points: 1000
seed: null
clamp_factor: 5.0
domain_margin: 0.25        # out-of-domain box: training min/max widened by this many RBF lengthscales
