# SGPR (Titsias' collapsed bound, gpytorch InducingPointKernel): inducing locations and
# hyperparameters learned with Adam (sgpr_iter steps at lr), started from the exact model;
# exported as its mean. Every key and its default: napas_gpt.gp.config.ModelConfig.
defaults:
  - base_model
  - _self_
name: sgpr
