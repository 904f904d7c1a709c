# The exact GP (paper Section 3). Schema and defaults: napas_gpt.gp.config.ModelConfig
# (model/base_model); the exact model uses none of its sparse keys.
defaults:
  - base_model
  - _self_
name: exact
num_inducing: null
selection: null
