# The digital twin of NAPAS. Every effect: enabled, scale (1.0 = realistic default) and
# physical parameters in SI units. Override e.g. twin.effects.tilt_trend.scale=2.
# Add your own: +twin.effects.my_effect._target_=mylab.MyEffect (see napas_gpt/twin/effects.py).
seed: 0
mass: 9.4            # kg, translator
inertia: [0.07, 0.07, 0.14]   # kg m^2 (Jx, Jy, Jz)
gravity: 9.81        # m/s^2
effects:
  magnet_pitch_ripple:
    _target_: napas_gpt.twin.effects.MagnetPitchRipple
    enabled: true
    scale: 1.0
    pitch: 0.027             # m, magnet pitch seen by the coils (paper: 2.5-3 cm)
    amplitude: 3.0           # N, fundamental in each of u, v
    cross_amplitude: 1.0     # N, cos(ku) cos(kv) term
    harmonics: [[2, 0.35, 0.6], [3, 0.45, 1.3]]   # [order, amplitude N, phase rad]
    phase_x: 0.4
    phase_y: -0.9
  magnet_inconsistency:
    _target_: napas_gpt.twin.effects.MagnetInconsistency
    enabled: true
    scale: 1.0
    std: 0.9                 # N, additive smooth field
    length: 0.02             # m, correlation length
    modulation_std: 0.25     # relative modulation of the ripple fundamental
    pitch: ${..magnet_pitch_ripple.pitch}
    ripple_amplitude: ${..magnet_pitch_ripple.amplitude}
    phase_x: ${..magnet_pitch_ripple.phase_x}
    phase_y: ${..magnet_pitch_ripple.phase_y}
    seed: 7
  tilt_trend:
    _target_: napas_gpt.twin.effects.TiltTrend
    enabled: true
    scale: 1.0
    gap_stiffness: 4.0e4     # N/m, levitation force vs airgap
    chi0: -120.0e-6          # rad, static coil-array tilt
    psi0: 180.0e-6
    center: [0.055, 0.055]   # m
  frame_coupling:
    _target_: napas_gpt.twin.effects.FrameCoupling
    enabled: true
    scale: 1.0
    gap_stiffness: 1.0e5     # N/m on z_M^C
    x_stiffness: 1.5e4       # N/m on x_M^C
    y_stiffness: -1.0e4      # N/m on y_M^C
  # Loop effects (napas_gpt.twin.loop_effects): forces from the motion and commands, sensor
  # errors. Off by default: the quasi-static grid cannot see them; the closed loop does.
  eddy_damping:            # F_z = -c_z v_z + c_d |v_xy|^2 / w, F_xy = -c_d v_xy
    _target_: napas_gpt.twin.loop_effects.EddyDamping
    enabled: false
    scale: 1.0
    damping: 40.0          # N s/m, c_z
    drag: 20.0             # N s/m, c_d (in-plane)
    characteristic_speed: 2.0   # m/s, w = 2 / (mu0 sigma d)
    in_plane_drag: true
  force_crosstalk:         # F_z = k_x F_x,cmd + k_y F_y,cmd (commutation error)
    _target_: napas_gpt.twin.loop_effects.ForceCrosstalk
    enabled: false
    scale: 1.0
    x_to_z: 0.02
    y_to_z: -0.015
  actuator_delay:          # applied wrench = command delayed by `delay`
    _target_: napas_gpt.twin.loop_effects.ActuatorDelay
    enabled: false
    scale: 1.0
    delay: 1.0e-3          # s (two samples at 2 kHz)
    axes: all              # all | a name | a list of x, y, z, rx, ry, rz
  gain_error:              # applied = (1 + error) * command
    _target_: napas_gpt.twin.loop_effects.GainError
    enabled: false
    scale: 1.0
    error: 0.01
    axes: z
  sensor_periodic_error:   # q_meas[axis] += a sin(2 pi q[source_axis] / period + phase)
    _target_: napas_gpt.twin.loop_effects.SensorPeriodicError
    enabled: false
    scale: 1.0
    amplitude: 5.0e-9      # m
    period: 3.164e-7       # m (He-Ne wavelength / 2)
    phase: 0.0             # rad
    axis: z
    source_axis: y
drift:                        # air-mount motion of the coil/metrology pose (m, rad)
  between_std: [5.0e-6, 5.0e-6, 2.0e-6, 5.0e-6, 5.0e-6, 10.0e-6]
  within_std: [1.0e-6, 1.0e-6, 0.7e-6, 1.0e-6, 1.0e-6, 2.0e-6]
  correlation_time: 900.0     # s
  nominal: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
sensors:
  pose_noise: [0.1e-6, 0.1e-6, 0.1e-6, 0.2e-6, 0.2e-6, 0.2e-6]   # m, rad
  force_noise: 0.34           # N, settled z force per grid point
  position_noise: 5.0e-9      # m
