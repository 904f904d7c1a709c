# Closed-loop simulation settings (napas_gpt.sim.loop). Every key and its default:
# napas_gpt.sim.config.SimConfig (sim/base_default): method, tol, max_iter, block_length,
# noise, rotation_noise, initial_state, speed_sweep, threads.
# The "real" plant's loop effects are twin effects (twin.effects.<name>.enabled=true).
defaults:
  - base_default
  - _self_
