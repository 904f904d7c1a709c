# A CSV export with one header row (e.g. from a scope or a data logger): time in ms,
# positions in mm, angles in mrad, one column per axis. A header "q_x [mm]" is also found as
# "q_x".
defaults:
  - base_log_mapping
  - _self_
description: CSV, one column per axis, ms / mm / mrad
t:
  source: time
  unit: ms
ref:
  source: [ref_x, ref_y, ref_z, ref_rx, ref_ry, ref_rz]
  unit: [mm, mrad]
q:
  source: [q_x, q_y, q_z, q_rx, q_ry, q_rz]
  unit: [mm, mrad]
q_cm:
  source: [cm_x, cm_y, cm_z, cm_rx, cm_ry, cm_rz]
f_fb:
  source: [fb_x, fb_y, fb_z, fb_rx, fb_ry, fb_rz]
f_ff:
  source: [ff_x, ff_y, ff_z, ff_rx, ff_ry, ff_rz]
