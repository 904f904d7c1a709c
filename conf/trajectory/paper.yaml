# Validation trajectory (paper Section 4): 4th-order (Lambrechts) moves through
# paper_validation_waypoints(): +y, diagonal +x/-y, +y, back to the start, x, y in [0.015, 0.055] m.
# The paper gives no bounds. The scan speed sets the uncompensated z error (the ripple's
# temporal frequency v / 27 mm sits below the 1.9 Hz integrator corner, |PS| ~ omega / k_i):
#   vmax [mm/s]      2     3     5    10    20    50
#   l2/sqrt(N) [um]  7.7  11.4  18.4  33.7  55.1  75.8   (paper: 6.4)
#   l_inf [um]      22.5  33.6  55.4 106.7 193.9 348.5   (paper: 21.9)
# 2 mm/s meets the paper's l2 (+20 %), constant-velocity l2 (7.9 vs 10.2 um) and l_inf (+3 %).
# See napas_gpt/sim/experiment.py for the full table.
vmax: 0.002          # m/s, scan speed
amax: 0.02           # m/s^2 (peak in-plane force m a < 0.2 N)
jmax: 0.5            # m/s^3
dmax: 20.0           # m/s^4
dwell: 1.0           # s, standstill between moves
lead_in: 0.5         # s, standstill before the first move
lead_out: 1.0        # s, after the last move (settling)
z_reference: 0.0     # m, levitation set point in the metrology frame
waypoints: null      # [[x, y], ...] m; null: the paper's path
