# A dSPACE ControlDesk recorder .mat file: X(i).Data the time rasters, Y(k).Name / Y(k).Data
# one entry per signal, named by model path. A name matches the full path or any trailing
# part of it ("Sensors/q_x" for "Model Root/Sensors/q_x"); "re:<pattern>" is a regular
# expression that must match one signal. Signals on another raster (the air-mount estimate
# at a lower rate) are interpolated onto the finest one, with a warning.
defaults:
  - base_log_mapping
  - _self_
description: dSPACE ControlDesk recorder, one signal per axis, mm / mrad / um / urad
t:
  source: null                    # the finest raster among the mapped signals
ref:
  source: [Setpoint/ref_x, Setpoint/ref_y, Setpoint/ref_z, Setpoint/ref_rx, Setpoint/ref_ry, Setpoint/ref_rz]
  unit: [mm, mrad]
q:
  source: [Sensors/q_x, Sensors/q_y, Sensors/q_z, Sensors/q_rx, Sensors/q_ry, Sensors/q_rz]
  unit: [mm, mrad]
q_cm:
  source: ["re:Airmount/.*x$", "re:Airmount/.*y$", "re:Airmount/.*z$", "re:Airmount/.*chi$", "re:Airmount/.*psi$", "re:Airmount/.*zeta$"]
  unit: [um, urad]
f_fb:
  source: [Feedback/Fx, Feedback/Fy, Feedback/Fz, Feedback/Tx, Feedback/Ty, Feedback/Tz]
  unit: [N, N*m]
f_ff:
  source: [Feedforward/Fx, Feedforward/Fy, Feedforward/Fz, Feedforward/Tx, Feedforward/Ty, Feedforward/Tz]
  unit: [N, N*m]
