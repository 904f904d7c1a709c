# Paper Section 3.1: x, y in [0.01, 0.1] m, ~2 mm step, 6 repetitions.
x_min: 0.01
x_max: 0.1
y_min: 0.01
y_max: 0.1
step: 0.002
repetitions: 6
dwell: 1.5        # s per grid point (settle + average); sets the air-mount drift within a run
serpentine: true
