"""napas_gpt.sim: reference trajectories, feedback design and the 6-DOF closed-loop simulation.

* :mod:`~napas_gpt.sim.profile` -- 4th-order (Lambrechts) point-to-point set points.
* :mod:`~napas_gpt.sim.trajectory` -- x-y move sequences built of them, with motion phases.
* :mod:`~napas_gpt.sim.control` -- per-axis PID + lead + low-pass design and loop analysis.
* :mod:`~napas_gpt.sim.plant` -- the simulated plant (rigid body, a static disturbance,
  :mod:`napas_gpt.effects` plug-ins); :mod:`~napas_gpt.sim.twin_plant` -- the twin as a plant.
* :mod:`~napas_gpt.sim.reference` -- the sampled 6-DOF reference.
* :mod:`~napas_gpt.sim.lifted` -- the per-axis LTI loops, filtered in blocks (the engine).
* :mod:`~napas_gpt.sim.problem`, :mod:`~napas_gpt.sim.solver`, :mod:`~napas_gpt.sim.dense`
  -- the fixed point over state-dependent terms, and the per-step fallback.
* :mod:`~napas_gpt.sim.feedforward` -- exported-predictor (or oracle) z feedforward.
* :mod:`~napas_gpt.sim.result` -- :class:`~napas_gpt.sim.result.SimResult` and its log.
* :mod:`~napas_gpt.sim.loop` -- :func:`~napas_gpt.sim.loop.simulate` (batched closed loop).
* :mod:`~napas_gpt.sim.replay` -- :func:`~napas_gpt.sim.replay.replay` of a log on a
  nominal plant (no twin import: the gap diagnosis uses it).
* :mod:`~napas_gpt.sim.experiment` -- the paper's validation experiment (Tables 2-3, Fig. 5).

Submodules are imported explicitly (``from napas_gpt.sim.loop import simulate``) so that the
numpy-only design tools do not pull in torch.
"""
