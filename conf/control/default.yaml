# Per-axis PID + lead + 2nd-order low-pass on the rigid-body-decoupled stage
# (napas_gpt.sim.control), 9.5 Hz: the paper's low-bandwidth validation controller.
# Every key and its default: napas_gpt.sim.config.ControlConfig (control/base_default):
# bandwidth_hz, fs, integrator_ratio, lead_ratio, lowpass_ratio, lowpass_damping, masses.
defaults:
  - base_default
  - _self_
