# @package _global_
# Closed-loop simulation settings (napas_gpt.sim.loop) and the dynamic / sensor effects of the
# "real" plant. This file is a _global_ package: besides `sim` it adds the loop effects to
# `twin.effects` (all off), so `twin.effects.<name>.enabled=true` switches one on.
sim:
  method: fixed_point      # fixed_point (fast, lifted filter + fixed point) | dense (per-step torch loop)
  tol: 1.0e-12             # m, fixed-point stop: largest position change between passes
  max_iter: 50             # passes before falling back to the dense loop
  block_length: 32         # samples per block of the lifted filter
  noise: true              # interferometer and pose-estimate noise (twin.sensors)
  rotation_noise: 5.0e-8   # rad, rotational interferometer noise (5 nm over ~0.1 m)
  initial_state: equilibrium   # equilibrium (settled at the start) | rest (empty integrator)
  speed_sweep: []          # m/s; e.g. [0.002, 0.005, 0.01]: also write speed_sweep.json

twin:
  effects:
    eddy_damping:            # F_z = -c_z v_z + c_d |v_xy|^2 / w, F_xy = -c_d v_xy
      _target_: napas_gpt.sim.plant.EddyDamping
      enabled: false
      scale: 1.0
      damping: 40.0          # N s/m, c_z
      drag: 20.0             # N s/m, c_d (in-plane)
      characteristic_speed: 2.0   # m/s, w = 2 / (mu0 sigma d)
      in_plane_drag: true
    force_crosstalk:         # F_z = k_x F_x,cmd + k_y F_y,cmd (commutation error)
      _target_: napas_gpt.sim.plant.ForceCrosstalk
      enabled: false
      scale: 1.0
      x_to_z: 0.02
      y_to_z: -0.015
    actuator_delay:          # applied wrench = command delayed by `delay`
      _target_: napas_gpt.sim.plant.ActuatorDelay
      enabled: false
      scale: 1.0
      delay: 1.0e-3          # s (two samples at 2 kHz)
      axes: all              # all | a name | a list of x, y, z, rx, ry, rz
    gain_error:              # applied = (1 + error) * command
      _target_: napas_gpt.sim.plant.GainError
      enabled: false
      scale: 1.0
      error: 0.01
      axes: z
    sensor_periodic_error:   # q_meas[axis] += a sin(2 pi q[source_axis] / period + phase)
      _target_: napas_gpt.sim.plant.SensorPeriodicError
      enabled: false
      scale: 1.0
      amplitude: 5.0e-9      # m
      period: 3.164e-7       # m (He-Ne wavelength / 2)
      phase: 0.0             # rad
      axis: z
      source_axis: y
