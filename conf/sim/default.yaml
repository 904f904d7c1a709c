# Closed-loop simulation settings (napas_gpt.sim.loop). The "real" plant's loop effects are
# twin effects: conf/twin/napas.yaml (twin.effects.<name>.enabled=true switches one on).
method: fixed_point      # fixed_point (fast, lifted filter + fixed point) | dense (per-step torch loop)
tol: 1.0e-12             # m, fixed-point stop: largest position change between passes
max_iter: 50             # passes before falling back to the dense loop
block_length: 32         # samples per block of the lifted filter
noise: true              # interferometer and pose-estimate noise (twin.sensors)
rotation_noise: 5.0e-8   # rad, rotational interferometer noise (5 nm over ~0.1 m)
initial_state: equilibrium   # equilibrium (settled at the start) | rest (empty integrator)
speed_sweep: []          # m/s; e.g. [0.002, 0.005, 0.01]: also write speed_sweep.json
