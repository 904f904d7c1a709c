# A Simulink model logging with "To Workspace" blocks, Save format "Structure With Time"
# (sig.time, sig.signals.values): positions in mm, angles in mrad, forces in N / N m.
#   python scripts/import_data.py in=run42.mat mapping=simulink_example out=run42.npz
# Each key: source, columns (1-based), unit, axes, time, scale, default
# (napas_gpt.data.lab.mapping.SignalMapping).
defaults:
  - base_log_mapping
  - _self_
description: Simulink To Workspace blocks (Structure With Time), mm / mrad
t:
  source: null                    # the finest of the signals' own time vectors (sig.time)
ref:
  source: ref_pose                # a Structure With Time variable: its values and its time
  unit: [mm, mrad]                # one unit per dimension: lengths mm, angles mrad
q:
  source: meas_pose
  unit: [mm, mrad]
  axes: [y, x, z, rz, ry, rx]     # the block's column order
q_cm:
  source: cm_pose.signals.values  # a struct path works too
  unit: [um, urad]
f_fb:
  source: ctrl_wrench             # one 12-column signal: [feedback, feedforward]
  columns: [1, 2, 3, 4, 5, 6]
f_ff:
  source: ctrl_wrench
  columns: [7, 8, 9, 10, 11, 12]
