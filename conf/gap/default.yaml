# Sim-to-real gap diagnosis (napas_gpt.gap). Mirrors napas_gpt.gap.core.DEFAULTS.
sim:
  backend: auto            # auto (the closed-loop simulator if importable) | torch | linear
  fs: 2000.0               # Hz, the sim's control rate; a log at another rate is an error (null: follow the log)
  masses: null             # kg, kg m^2 (x, y, z, rx, ry, rz); null = NAPAS 9.4 kg, 0.07/0.07/0.14 kg m^2
  gravity: 9.81            # m/s^2
  controller:
    bandwidth_hz: 9.5      # + integrator_ratio, lead_ratio, lowpass_ratio, lowpass_damping
  controller_mismatch: error   # log made with another controller: error | use_log (rebuild from meta.controller)
  predictor: null          # exported GP predictor file: the learned static model as a plant term
  pose_lowpass_hz: 10.0    # Hz, zero-phase low-pass of the logged coil/metrology pose (its estimate is noisy)
split:                     # without a held-out log, part of the real log is held out:
  mode: blocks             # blocks: 2 of every 5 consecutive blocks | tail: the last part
  block_s: 0.5             # s, block length (blocks)
  heldout_fraction: 0.4    # tail: the last 40 % of the log, cut at a standstill
min_segment_s: 0.05        # valid stretches shorter than this (s) are not used
attribution:
  noise:
    band_hz: [250.0, 0.45]     # first estimate, raw gap: 250 Hz .. 0.45 fs (< 1: fraction of fs)
    nperseg: 256               # Welch segment of the first estimate
    residual_band_hz: [20.0, 0.45]   # final estimate, on the residual of the whole library
    residual_nperseg: 1024
    weight_corner_hz: 50.0     # S_eff = S + S(corner): bounds the weight of DC
  significance:
    z_critical: 5.0            # held-out improvement vs its noise-only std
    min_step_fraction: 0.2     # ... and >= 20 % of the remaining held-out gap above the floor
    min_explained: 0.5         # selected effects explain < 50 % of a clear gap -> 'unexplained'
    gap_excess_min: 0.05       # a gap is present if its excess energy is >= 5 % of the noise (and z sigma)
    max_effects: 4
localize:
  settling_time: 0.25          # s of standstill after motion labelled 'settling'
  display_lowpass_hz: 100.0    # time-domain force gap is shown below this
  bands: [0.0, 1.0, 5.0, 20.0, 100.0, .inf]   # Hz
  space_bin: 0.002             # m, x-y map bins
  pitch_range: [0.015, 0.04]   # m, pitch search for the coherence regressors
candidates:                    # the library; add your own with _target_ (a Candidate subclass)
  magnet_pitch_ripple:
    _target_: napas_gpt.gap.candidates.MagnetPitchRipple
  frame_coupling:
    _target_: napas_gpt.gap.candidates.FrameCoupling
  tilt_trend:
    _target_: napas_gpt.gap.candidates.TiltTrend
  eddy_damping:
    _target_: napas_gpt.gap.candidates.EddyDamping
  force_crosstalk:
    _target_: napas_gpt.gap.candidates.ForceCrosstalk
  actuator_delay:
    _target_: napas_gpt.gap.candidates.ActuatorDelay
  gain_error:
    _target_: napas_gpt.gap.candidates.GainError
  sensor_periodic_error:
    _target_: napas_gpt.gap.candidates.SensorPeriodicError
