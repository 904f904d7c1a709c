"""Helpers for tests and benchmarks only: small, fast stand-ins for the paper-size pipeline.

Nothing in the library imports this module; it may import every stage.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from napas_gpt.export import save_torch_export, save_torchscript
from napas_gpt.export.spec import training_domain
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.sparse import SubsetOfRegressors
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import Twin

__all__ = ["quick_predictor"]


def quick_predictor(
    twin: Twin,
    path: str | Path,
    *,
    step: float = 0.004,
    repetitions: int = 3,
    num_points: int = 800,
    num_inducing: int = 200,
    kernel: str = "linear_rbf_periodic",
    adam_steps: int = 40,
    seed: int = 0,
) -> Path:
    """A small exported predictor (TorchScript ``.pt`` or ``.pt2``) for tests and benchmarks.

    A coarse twin grid (``step``, ``repetitions``), an exact GP on ``num_points`` of it
    (physics initialisation, ``adam_steps`` Adam steps on the marginal likelihood), then the
    Subset-of-Regressors mean on ``num_inducing`` random training points, exported through
    :mod:`napas_gpt.export`. Not the paper's model (use the main job for that).
    """
    ds = grid_experiment(twin, GridSpec(step=step, repetitions=repetitions), seed=seed)
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(ds.y), size=min(num_points, len(ds.y)), replace=False))
    model = DisturbanceGP(ds.w[idx], ds.y[idx], kernel)
    pitch = 0.027
    effect = twin.effects.get("magnet_pitch_ripple")
    if effect is not None and hasattr(effect, "pitch"):
        pitch = float(effect.pitch)
    model.initialize_from_physics(pitch=pitch)
    if adam_steps > 0:
        torch.manual_seed(seed)
        optimizer = torch.optim.Adam(model.parameters(), lr=0.05)
        model.train()
        for _ in range(adam_steps):
            optimizer.zero_grad()
            loss = -model.marginal_log_likelihood()
            loss.backward()
            optimizer.step()
    model.eval()
    inducing = rng.choice(len(idx), size=min(num_inducing, len(idx)), replace=False)
    sr = SubsetOfRegressors.from_exact(model, model.train_z[torch.as_tensor(inducing)])
    box = training_domain(ds.w, np.asarray(model.hyperparameters()["rbf_lengthscale_physical"]))
    spec = sr.to_predictor_spec(
        domain_low=box[0],
        domain_high=box[1],
        clamp=5.0 * float(np.abs(ds.y).max()),
        metadata={"model": "sr", "note": "napas_gpt.testing.quick_predictor"},
    )
    path = Path(path)
    if path.suffix == ".pt2":
        return save_torch_export(spec, path)
    return save_torchscript(spec, path)
