# The main job: the whole pipeline on the twin, report.md in the run directory.
defaults:
  - twin: napas
  - grid: paper
  - data: grid
  - model: exact
  - train: adam
  - trajectory: paper
  - control: default
  - sim: default
  - _self_

kernel:
  name: linear_rbf_periodic   # the kernel used downstream (SR, export, simulation)
ablation:
  kernels: [rbf, linear_rbf, linear_rbf_periodic]

hydra:
  run:
    dir: outputs/reproduce/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
sparse:
  methods: [random_best_of, greedy, kmeans, sgpr]
  sizes: [50, 100, 200, 400]
  method_sizes:      # per-method override of `sizes`: SGPR trains its points (~2 min per run)
    sgpr: [200]
  model:             # keys of conf/model/sr.yaml; the exact model comes from the ablation
    name: sr
  deploy:            # the predictor exported and flown in the closed loop
    selection: sgpr
    num_inducing: 200
