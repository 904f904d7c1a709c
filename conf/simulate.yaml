# Closed-loop validation of the GP feedforward (paper Section 4, Tables 2-3, Fig. 5):
#   python scripts/simulate.py predictor=outputs/reproduce/.../predictor.pt
#   python scripts/simulate.py predictor=p.pt2 twin.effects.force_crosstalk.enabled=true
#   python scripts/simulate.py predictor=null trajectory.vmax=0.005 control.bandwidth_hz=20
# Writes metrics.json, log_{none,gp,oracle}.npz and fig_validation.png to the run folder.
defaults:
  - twin: napas
  - trajectory: paper
  - control: default
  - sim: default
  - _self_

predictor: null      # exported predictor (.pt TorchScript, .pt2 torch.export, spec .pt); null: none + oracle only
seed: 0              # noise, air-mount offset and motion of the validation run
out_dir: ${hydra:runtime.output_dir}

hydra:
  run:
    dir: outputs/simulate/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
