# A canonical grid dataset and the paper's split. Keys and defaults (path: null = generate
# one on the twin; mapping: null = a canonical file, else conf/data/grid_mapping/<name>.yaml
# for a lab's own file; n_train; val_experiment: null = the last repetition; seed):
# napas_gpt.data.config.DataConfig (data/base_data). E.g. data.path=my_grid.mat
defaults:
  - base_data
  - _self_
