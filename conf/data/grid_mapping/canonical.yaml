# Our own grid datasets (napas_gpt.data.dataset): every key under its own name, SI units,
# the paper's input order; experiment optional (default 0, with a warning). All keys and
# defaults: napas_gpt.data.lab.mapping.GridMappingConfig (data/grid_mapping/base_grid_mapping).
defaults:
  - base_grid_mapping
  - _self_
