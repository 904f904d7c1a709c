# The paper's validation trajectory with its duty cycle (Section 4, Fig. 5, Tables 2-3), for
# twin=napas_machine. Same path as trajectory=paper (paper_validation_waypoints(): +y,
# diagonal +x/-y, +y, back to the start, x, y in [0.015, 0.055] m); what differs:
# - Steady-state intervals. The paper's constant-velocity l2 is above the whole one
#   (10.2 against 6.4 um): at standstill the integrator holds any static force, so the z
#   error lives in the motion, and the whole-trajectory l2 is about sqrt(f_cv) times the
#   constant-velocity one, f_cv = (6.4 / 10.2)^2 = 0.39 of the time at constant velocity.
#   24 s dwells and 12 s / 24 s lead-in / lead-out give f_cv = 0.40 (197 s in all).
# - Gentle acceleration. Fig. 5 plots 10 x the acceleration on the axes of the position [m]
#   and velocity [m/s], so 10 a is of their size: a = 2.5 mm/s^2 (10 a = 0.025), about 1 s
#   to reach the scan speed.
# - Scan speed 2.3 mm/s: the twin's ripple then gives about the paper's constant-velocity
#   error (the error grows linearly with the speed, docs/benchmarks.md).
# Every key and its default: napas_gpt.sim.config.TrajectoryConfig (trajectory/base_paper).
defaults:
  - base_paper
  - _self_

vmax: 0.0023
amax: 0.0025
jmax: 0.01
dmax: 0.05
dwell: 24.0
lead_in: 12.0
lead_out: 24.0
