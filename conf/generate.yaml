# Make a grid-experiment dataset on the twin: python scripts/generate.py out=grid.npz
defaults:
  - twin: napas
  - grid: paper
  - _self_
out: ${hydra:runtime.output_dir}/grid.npz
seed: ${twin.seed}
hydra:
  run:
    dir: outputs/generate/${now:%Y-%m-%d}/${now:%H-%M-%S}
