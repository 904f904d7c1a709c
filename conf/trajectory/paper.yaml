# Validation trajectory (paper Section 4): 4th-order (Lambrechts) moves through
# paper_validation_waypoints(): +y, diagonal +x/-y, +y, back to the start, x, y in [0.015, 0.055] m.
# The paper gives no bounds; the scan speed sets the uncompensated z error (see
# napas_gpt/sim/experiment.py and docs/benchmarks.md for the error against the speed).
# Every key and its default: napas_gpt.sim.config.TrajectoryConfig (trajectory/base_paper):
# vmax, amax, jmax, dmax, dwell, lead_in, lead_out, z_reference, waypoints (null: the paper's path).
defaults:
  - base_paper
  - _self_
