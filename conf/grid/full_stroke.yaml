# A full-stroke map (issue 13): the paper's 2 mm pitch and 6 repetitions over
# x, y in [0.01, 0.21] m (101 x 101 points, 61206 in all). Every other key and its default:
# napas_gpt.twin.grid.GridSpec (grid/base_paper). Train on it: scripts/full_stroke.py.
defaults:
  - base_paper
  - _self_
x_max: 0.21
y_max: 0.21
