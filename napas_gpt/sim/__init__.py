"""napas_gpt.sim: reference trajectories, feedback design and the 6-DOF closed-loop simulation.

* :mod:`~napas_gpt.sim.trajectory` -- 4th-order (Lambrechts) set points and x-y paths.
* :mod:`~napas_gpt.sim.control` -- per-axis PID + lead + low-pass design and loop analysis.
* :mod:`~napas_gpt.sim.plant` -- the simulated plant (rigid body, the twin's static
  disturbance) and the dynamic / sensor effect plug-ins.
* :mod:`~napas_gpt.sim.loop` -- :func:`~napas_gpt.sim.loop.simulate` (batched torch closed
  loop, exported-predictor feedforward) and :func:`~napas_gpt.sim.loop.replay` of logs.
* :mod:`~napas_gpt.sim.experiment` -- the paper's validation experiment (Tables 2-3, Fig. 5).

Submodules are imported explicitly (``from napas_gpt.sim.loop import simulate``) so that the
numpy-only design tools do not pull in torch.
"""
