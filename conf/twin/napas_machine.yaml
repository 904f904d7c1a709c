# The paper's machine: the twin of napas.yaml (same static effects, so the same grid
# and GP) with loop effects on at plausible magnitudes for a ~10 kg planar motor,
# calibrated so that the closed-loop validation (trajectory=paper_machine) flown with
# the exported GP reproduces the paper's Tables 2-3 (napas_gpt.sim.calibration).
# ASSUMPTION: the split between the effects is an assumption about a machine we do not have;
# the paper reports only the total z error, and the effects are not measured.
# Written by: python scripts/calibrate_twin.py predictor=/tmp/machine_predictor.pt hydra.run.dir=/tmp/mach/cal1 (do not edit by hand; re-run it).
# Achieved at calibration (paper | twin | band | within):
#   | l2_none | 6.4 um | 5.91 um | +-30 % | yes |
#   | linf_none | 21.9 um | 25.85 um | +-30 % | yes |
#   | l2cv_none | 10.2 um | 9.05 um | +-30 % | yes |
#   | reduction_l2_pct | 47.0 % | 93.2 % | +-10 points | no |
#   | reduction_linf_pct | 54.5 % | 91.8 % | +-10 points | no |
#   | reduction_l2cv_pct | 57.1 % | 93.4 % | +-10 points | no |
# MISSED: reduction_l2_pct, reduction_linf_pct, reduction_l2cv_pct; at the edge of the plausible range: force_crosstalk, eddy_damping, sensor_periodic_error (the bands are out of reach of these effects)
# Use: python scripts/simulate.py twin=napas_machine trajectory=paper_machine predictor=...
defaults:
  - base_napas
  - _self_

effects:
  force_crosstalk:
    # commutation for a magnet array located ~0.1 mm off: the force direction errs by 2 pi d / p ~ 2 % on the 27 mm pitch, so ~2 % of F_x,y,cmd lands on z
    # plausible: |k| 0.5-5 % (commutation position error 0.02-0.2 mm); calibrated, scale 2.5 of the base
    enabled: true
    x_to_z: 0.05
    y_to_z: -0.0375
  eddy_damping:
    # eddy currents in the coil array's conductive parts under the moving magnets: drag c_d v, lift c_d v^2 / w, z damping c_z v_z
    # plausible: c_d 2-50 N s/m, c_z 4-100 N s/m, w 2-45 m/s (thin-sheet formula, 1 mm aluminium: 45); calibrated, scale 0.1 of the base
    enabled: true
    damping: 4.0
    drag: 2.0
    characteristic_speed: 2.0
  sensor_periodic_error:
    # interferometer periodic nonlinearity on z (polarisation mixing), the effect no feedforward can remove
    # plausible: 1-10 nm at the 316.4 nm He-Ne half wavelength; calibrated, scale 2 of the base
    enabled: true
    amplitude: 1.0e-08
  actuator_delay:
    # one sample of computation plus amplifier and ZOH latency at 2 kHz
    # plausible: 0.5-2 ms; fixed, scale 1 of the base
    enabled: true
    delay: 0.001
  gain_error:
    # off: a z gain error scales the held m g: a constant the integrator absorbs, and on z it is confused with a payload (mass) error by the diagnosis
    enabled: false
