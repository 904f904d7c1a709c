# The full-stroke map (issue 13): the twin's 2 mm grid over 0.2 x 0.2 m, 6 repetitions
# (61206 points; grid/full_stroke), more than the exact GP holds. One run trains
#   - the exact GP on the paper's data.n_train subsample (its BFR: bfr_exact),
#   - SGPR on every training-repetition point (M = 500 learned inducing points; bfr_val),
#     exported as its SR-form mean: the deployable predictor (predictor_spec.pt; export
#     with scripts/export.py),
#   - SR with the exact model's hyperparameters on the SGPR points, over every point
#     (bfr_sr_exact_hypers; lower than SGPR's on the twin, docs/benchmarks.md).
# model=sr here exports that SR instead (it reports SGPR's BFR as bfr_sgpr).
#   python scripts/full_stroke.py
# Every key is train.yaml's; the model keys' defaults: napas_gpt.gp.config.ModelConfig.
defaults:
  - train
  - override grid: full_stroke
  - override model: sgpr
  - _self_
model:
  selection: sgpr
  num_inducing: 500
  sparse_points: 61206   # at most every training-repetition point
  selection_points: 0    # sgpr needs no selection split; its points stay in training
  # One SGPR step over 51k points costs O(N M^2), tens of seconds on 2 cores
  # (docs/benchmarks.md, bench_scaling): a short refinement from the exact model's
  # hyperparameters and the k-means points, not model/sgpr's full 300-step fit.
  sgpr_iter: 30
hydra:
  run:
    dir: outputs/full_stroke/${now:%Y-%m-%d}/${now:%H-%M-%S}
