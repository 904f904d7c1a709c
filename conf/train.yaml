# Train one GP disturbance model. Kernel ablation (paper Table 1):
#   python scripts/train.py -m kernel=rbf,linear_rbf,linear_rbf_periodic
defaults:
  - twin: napas
  - grid: paper
  - data: grid
  - kernel: linear_rbf_periodic
  - model: exact
  - train: adam
  - _self_

hydra:
  run:
    dir: outputs/train/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d}/${now:%H-%M-%S}
    # The job number only: the overrides are in <job>/.hydra/overrides.yaml and metrics.json
    # (override names made paths too long for the file system, and split on a '/').
    subdir: ${hydra.job.num}
  job:
    chdir: false
  callbacks:
    sweep_summary:
      _target_: napas_gpt.report.callbacks.SweepSummary
