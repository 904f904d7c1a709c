# Paper Section 3.1: x, y in [0.01, 0.1] m, ~2 mm step, 6 repetitions, dwell 1.5 s per point.
# Every key and its default: napas_gpt.twin.grid.GridSpec (grid/base_paper).
defaults:
  - base_paper
  - _self_
