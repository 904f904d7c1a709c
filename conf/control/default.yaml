# Per-axis PID + lead + 2nd-order low-pass on the rigid-body-decoupled stage
# (napas_gpt.sim.control). 9.5 Hz: the paper's low-bandwidth validation controller.
bandwidth_hz: 9.5        # Hz, crossover
fs: 2000.0               # Hz, sample rate of controller, trajectory and logs
integrator_ratio: 5.0    # integrator zero at bandwidth / 5
lead_ratio: 3.0          # lead zero at bandwidth / 3, pole at bandwidth * 3
lowpass_ratio: 8.0       # low-pass at 8 x bandwidth
lowpass_damping: 0.7
masses: [9.4, 9.4, 9.4, 0.07, 0.07, 0.14]   # kg, kg m^2: the design model (x, y, z, rx, ry, rz)
