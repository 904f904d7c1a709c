# A lab's grid experiment saved from MATLAB: the translator position in mm (N x 2), the
# coil/metrology pose estimate in um / urad in the lab's order (N x 6), the settled force
# commands, the repetition index.
#   python scripts/train.py data.path=grid.mat data.mapping=lab_example
defaults:
  - base_grid_mapping
  - _self_
description: lab grid export, mm / um / urad, pose in the order z, x, y, chi, psi, zeta
w:
  source: [pos, cm]               # concatenated: 2 + 6 columns
  unit: [mm, mm, um, um, um, urad, urad, urad]     # one per column
  axes: [x_T_M, y_T_M, z_M_C, x_M_C, y_M_C, chi_M_C, psi_M_C, zeta_M_C]
fz:
  source: Fz_cmd
fz_ff:
  source: Fz_ff
experiment:
  source: rep
