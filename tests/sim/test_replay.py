"""napas_gpt.sim.replay: a replayed log reproduces the run, differentiably."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from napas_gpt.data.log import load_log, save_log
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.replay import replay
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin.loop_effects import (
    ForceCrosstalk,
)

FS = 2000.0
TS = 1.0 / FS


def test_replay_reproduces_a_log_and_is_differentiable(twin, controller, short_move, tmp_path):
    quiet = plant_from_twin(twin, noise=False)
    logged = simulate(short_move, controller, quiet, seed=2)
    path = save_log(logged.to_log({"note": "test"}), tmp_path / "log.npz")
    log = load_log(path)
    assert log.meta["twin_ground_truth"]["effects"]["magnet_pitch_ripple"]["enabled"]
    model = RigidBodyPlant.nominal(static_model=twin.static_disturbance)
    again = replay(log, controller, model)
    assert np.abs(again.error[0].numpy() - log.error).max() < 1e-12
    # A candidate effect with a trainable parameter: d(error)/d(parameter) exists and is
    # the finite-difference slope.
    candidate = ForceCrosstalk(x_to_z=0.0, y_to_z=0.01)
    (k,) = candidate.trainable("y_to_z")
    result = replay(log, controller, model, extra_effects=[candidate])
    loss = result.error[0, :, 2].pow(2).sum()
    loss.backward()
    step = 1e-4
    with torch.no_grad():
        k += step
        up = replay(log, controller, model, extra_effects=[candidate]).error[0, :, 2].pow(2).sum()
        k -= 2 * step
        down = replay(log, controller, model, extra_effects=[candidate]).error[0, :, 2].pow(2).sum()
    assert float(k.grad) == pytest.approx(float(up - down) / (2 * step), rel=1e-4)
