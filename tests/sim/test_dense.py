"""napas_gpt.sim.dense: the per-step loop equals the fixed point with every loop effect on."""

from __future__ import annotations

from napas_gpt.sim.loop import simulate
from napas_gpt.sim.solver import LoopOptions
from napas_gpt.sim.trajectory import xy_path
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin import loop_effects

FS = 2000.0
TS = 1.0 / FS


def test_fixed_point_equals_dense_loop(light_twin, controller):
    """All five effects on, noise on: fixed point == per-step loop within 1e-10 m."""
    move = xy_path([[0.03, 0.02], [0.033, 0.024]], 0.03, 0.6, 20.0, 1000.0, TS, lead_in=0.02)
    effects = [
        loop_effects.EddyDamping(characteristic_speed=0.05),
        loop_effects.ForceCrosstalk(),
        loop_effects.ActuatorDelay(delay=7e-4),
        loop_effects.GainError(error=0.05, axes=["z", "x"]),
        loop_effects.SensorPeriodicError(source_axis="y"),
    ]
    plant = plant_from_twin(light_twin, effects=effects)
    fast = simulate(move, controller, plant, seed=4)
    dense = simulate(move, controller, plant, seed=4, options=LoopOptions(method="dense"))
    assert fast.info["method"] == "fixed_point" and fast.info["passes"] > 2
    assert float((fast.q - dense.q).abs().max()) < 1e-10
    assert float((fast.f_fb - dense.f_fb).abs().max()) < 1e-6
    assert float((fast.error - dense.error).abs()[..., 2].max()) < 1e-10
