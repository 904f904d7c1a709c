# Calibrate the machine preset conf/twin/napas_machine.yaml (napas_gpt.sim.calibration):
#   python scripts/calibrate_twin.py predictor=outputs/reproduce/.../predictor/predictor.pt
# Fits the searched loop-effect magnitudes so that the validation on trajectory=paper_machine
# reproduces the paper's Tables 2-3, flies the result, prints paper | twin and writes the preset.
defaults:
  - twin: napas              # the base: static effects as in the main job, loop effects off
  - trajectory: paper_machine
  - control: default
  - sim: default
  - _self_

predictor: ???               # the exported GP predictor (.pt) flown as the feedforward
preset: conf/twin/napas_machine.yaml   # written atomically
grid_points: 7               # coarse search grid per searched magnitude, before L-BFGS-B
seed: 0                      # noise, air-mount offset and motion of the validation run
out_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: outputs/calibrate_twin/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
