# The main job: the whole pipeline on the twin, report.md in the run directory.
defaults:
  - twin: napas                          # the grid experiment and section 7's gap demo
  - twin@validation.twin: napas_machine  # section 6: the paper's machine (loop effects on)
  - grid: paper
  - data: grid
  - model: exact
  - train: adam
  - trajectory: paper_machine            # section 6: the paper's duty cycle (197 s)
  - control: default
  - sim: default
  - gap: default
  - _self_

kernel:
  name: linear_rbf_periodic   # the kernel used downstream (SR, export, simulation)
ablation:
  kernels: [rbf, linear_rbf, linear_rbf_periodic]
  data_sizes: [300, 1000]    # the kernels again on fewer training points (data efficiency)
  init_default_sizes: [1000] # and from gpytorch's default start (train.init=default) at these N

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
validation:          # section 6 (paper Tables 2-3): the deployed GP and the class the paper flew
  paper_predictor:   # paper Section 4: Linear + RBF, SR on the best of 1000 random 200-point subsets
    kernel: linear_rbf
    selection: random_best_of
    num_inducing: 200
  diagnosis:         # section 6b: the gap diagnosis of this validation's own feedforward-on log
    enabled: true
    variant: gp_paper  # which flown run: gp (the deployed GP) or gp_paper
    seed: 101          # noise and air-mount realisation of the held-out flight
    window_s: null     # [t0, t1] s: diagnose only this part of the run (null: all of it)
    map_correction:    # where the diagnosis finds the learned map's error (generic finding): a
      enabled: true    # table over the reference x-y, learned from a second flight of the path
      learning_seed: 102 # that flight's noise and air-mount motion (not the validation's)
      spacing_m: 0.002 # node spacing [m] (the magnet pitch is 27 mm)
      smoothing: 1.0e-6  # first-difference penalty (relative to the data term)
    heldout:           # a second path on the same machine at the same speed (trajectory keys)
      vmax: 0.0023
      amax: 0.0025
      jmax: 0.01
      dmax: 0.05
      dwell: 4.0
      lead_in: 2.0
      lead_out: 4.0
      waypoints: [[0.03, 0.08], [0.07, 0.08], [0.07, 0.04]]
gap_demo:            # section 7: one sim-to-real gap diagnosis (napas_gpt.gap) on twin logs
  withheld: [eddy_damping]   # twin.effects switched on in the "real" plant only (loop effects)
  seed: 100                  # noise and air-mount realisation of the two logs
  trajectories:              # conf/trajectory keys; two different paths, ~10-15 s each
    train:                   # the paper's path (waypoints null), faster than the validation run
      vmax: 0.05
      amax: 0.5
      jmax: 10.0
      dmax: 500.0
      dwell: 1.0
      lead_in: 1.0
      lead_out: 1.0
      waypoints: null
    heldout:
      vmax: 0.04
      amax: 0.5
      jmax: 10.0
      dmax: 500.0
      dwell: 0.4
      lead_in: 0.5
      lead_out: 0.5
      waypoints: [[0.03, 0.08], [0.09, 0.08], [0.09, 0.03], [0.03, 0.03], [0.06, 0.06]]
