# Our own closed-loop logs (napas_gpt.data.log): every key under its own name, SI units,
# canonical axis order; q_cm optional (default 0, with a warning). All keys and defaults:
# napas_gpt.data.lab.mapping.LogMappingConfig (data/log_mapping/base_log_mapping).
defaults:
  - base_log_mapping
  - _self_
