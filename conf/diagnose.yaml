# Diagnose the sim-to-real gap of a closed-loop log (napas_gpt.gap):
#   python scripts/diagnose.py real=real.npz [heldout=other.npz] [sim.predictor=predictor.pt]
# writes gap_report.json, gap_report.md and figures into the run directory.
defaults:
  - gap: default
  - _self_
real: ???          # the measured log (.npz / .mat, napas_gpt.data.log format)
heldout: null      # a second log (another trajectory) to rank on; null: hold out part of `real`
log_mapping: null  # a lab's own log format: conf/data/log_mapping/<name>.yaml (or a path); null: canonical
progress: true     # a line on stderr as each stage of the diagnosis starts and ends
sim:               # shorthand overrides of gap.sim (other keys: gap.sim.<key>=...)
  predictor: null  # exported GP predictor file: the sim's learned static model
hydra:
  run:
    dir: outputs/diagnose/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
