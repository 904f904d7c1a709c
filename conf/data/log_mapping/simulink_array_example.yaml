# The model of simulink_example with the To Workspace blocks on Save format "Array": plain
# matrices, the time in the model's tout (Configuration > Data Import/Export > Time).
defaults:
  - simulink_example
  - _self_
description: Simulink To Workspace blocks (Array) and tout, mm / mrad
t:
  source: tout
q_cm:
  source: cm_pose
