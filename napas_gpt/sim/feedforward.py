"""The learned (or oracle) z feedforward: loading exported predictor files, evaluating them.

Paper Section 4: the predictor is fed ``w_ff = [x_ref, y_ref, q_cm_meas]`` (the reference
replaces the measured x, y; the pose is the eddy-current estimate). Since the GP target is
``fz_ff - fz``, its prediction is the disturbance itself (gravity excluded), and the
feedforward adds minus the prediction. The ``oracle`` uses the twin's true disturbance at
the reference and the true pose: the best a static feedforward can do.

Compensation (:mod:`napas_gpt.export.compensation`): an exported predictor may carry a
compensation feedforward, a wrench (T, 6) from the 24 reference signals (pose, velocity,
acceleration, jerk); :func:`feedforward_compensation` evaluates it for the whole
trajectory in one call of the artifact's own function and the loop adds it to the
feedforward wrench. By default (``"auto"``) a predictor artifact's compensation is flown
with it; another source (an artifact, a spec, a callable) can be given instead.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from napas_gpt.data.dataset import INPUT_NAMES
from napas_gpt.effects import DTYPE
from napas_gpt.errors import NapasError
from napas_gpt.export import LoadedPredictor, load_predictor
from napas_gpt.export.compensation import CompensationSpec, reference_compensation
from napas_gpt.sim.plant import RigidBodyPlant, StaticDisturbance

__all__ = [
    "FeedforwardSpec",
    "compensation_function",
    "evaluate_static",
    "feedforward_compensation",
    "feedforward_label",
    "feedforward_z",
    "gp_inputs",
    "load_feedforward_predictor",
    "predictor_function",
    "preload_predictors",
]

# Rows per call of a static disturbance model: large enough to amortise the per-call cost
# of the effects, small enough that the twin's (rows x 2 x 256) field scratch stays in cache.
STATIC_CHUNK = 2048
# Rows per call of an exported predictor: its (rows x M) kernel block is written by one
# product and read by the exp and the weighting; at 512 rows (0.8 MB for M = 200) it stays
# in the CPU cache between them, and the per-call overhead is still small. Each row's
# result is the same for any chunk.
PREDICTOR_CHUNK = 512

#: What may be passed as feedforward augmentation for one experiment: None (rigid body
#: only), "oracle", a predictor file path, a loaded predictor or a callable w -> F_hat.
FeedforwardSpec = Any


def load_feedforward_predictor(path: str | os.PathLike[str]) -> Any:
    """Load an exported predictor file (``.pt``, ``.pt2``, spec ``.pt``, C ``.so``).

    Goes through :func:`napas_gpt.export.load_predictor`, which checks the archive and
    the ``meta.json`` input layout (a file for another input layout raises NapasError).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise NapasError(f"predictor file {path} does not exist")
    loaded = load_predictor(path)
    names = loaded.meta.get("input_names")
    if names is not None and list(names) != list(INPUT_NAMES):
        raise NapasError(
            f"predictor {path}: input layout {names} is not the GP input w = {list(INPUT_NAMES)}"
        )
    return loaded


def predictor_function(
    predictor: Any,
) -> tuple[StaticDisturbance, Callable[[Tensor], tuple[Tensor, Tensor]] | None]:
    """``(F_hat(w), checked(w) -> (F_hat, out_of_domain))`` torch functions of ``w`` (N, 8).

    ``predictor``: a file path, a :class:`~napas_gpt.export.LoadedPredictor`, or a
    callable ``w -> F_hat`` (torch). TorchScript and spec predictors stay torch graphs
    (differentiable in ``w``); C predictors go through numpy.
    """
    if isinstance(predictor, (str, os.PathLike)):
        predictor = load_feedforward_predictor(predictor)
    if isinstance(predictor, LoadedPredictor):
        module = predictor.module
        if predictor.kind in ("torchscript", "spec"):
            return module, module.forward_checked
        if predictor.kind == "torch_export":
            if "out_of_domain" not in predictor.meta.get("outputs", []):
                return module, None
            return (lambda w: module(w)[0]), module

        def mean_numpy(w: Tensor) -> Tensor:
            return torch.from_numpy(predictor.predict(w.detach().cpu().numpy()))

        def checked_numpy(w: Tensor) -> tuple[Tensor, Tensor]:
            y, flags = predictor.predict_checked(w.detach().cpu().numpy())
            return torch.from_numpy(y), torch.from_numpy(flags)

        return mean_numpy, checked_numpy
    if callable(predictor):
        return predictor, None
    raise NapasError(
        f"feedforward predictor must be a file path, a loaded predictor or a callable, "
        f"got {type(predictor).__name__}"
    )


def evaluate_static(model: StaticDisturbance, w: Tensor) -> Tensor:
    """``model(w)`` for w (..., 8) in row chunks; keeps autograd only when w needs it."""
    flat = w.reshape(-1, w.shape[-1])
    track = torch.is_grad_enabled() and flat.requires_grad
    with torch.set_grad_enabled(track):
        parts = [model(flat[i : i + STATIC_CHUNK]) for i in range(0, flat.shape[0], STATIC_CHUNK)]
    out = torch.cat([torch.as_tensor(p, dtype=DTYPE).reshape(-1) for p in parts])
    return out.reshape(w.shape[:-1])


def gp_inputs(xy: Tensor, pose: Tensor) -> Tensor:
    """GP input ``w = [x, y, q_cm]`` (..., 8) from x-y (..., 2) and the pose (..., 6)."""
    return torch.cat([xy, pose], dim=-1)


def feedforward_label(spec: FeedforwardSpec) -> str:
    if spec is None:
        return "none"
    if isinstance(spec, str) and spec == "oracle":
        return "oracle"
    return "gp"


def feedforward_z(
    spec: FeedforwardSpec,
    xy_ref: Tensor,
    q_cm_true: Tensor,
    q_cm_meas: Tensor,
    plant: RigidBodyPlant,
    cache: dict[int, tuple[StaticDisturbance, Any]],
    where: str,
) -> tuple[Tensor, dict[str, Any]]:
    """Learned / oracle z feedforward (T,) and its description.

    ``xy_ref`` (T, 2) reference x, y; ``q_cm_true`` / ``q_cm_meas`` (T, 6) true and
    estimated coil/metrology pose."""
    n = xy_ref.shape[0]
    if spec is None:
        return torch.zeros(n, dtype=DTYPE), {"type": "rigid_body"}
    if isinstance(spec, str) and spec == "oracle":
        if plant.static_disturbance is None:
            raise NapasError(
                f"{where}: feedforward='oracle' needs a plant with a static disturbance"
            )
        w = gp_inputs(xy_ref, q_cm_true)
        return -evaluate_static(plant.static_disturbance, w), {
            "type": "rigid_body+oracle",
            "inputs": "reference x, y and true coil/metrology pose",
        }
    key = id(spec)
    if key not in cache:
        cache[key] = predictor_function(spec)
    mean, checked = cache[key]
    w = gp_inputs(xy_ref, q_cm_meas)
    flags = None
    if checked is None:
        f_hat = evaluate_static(mean, w)
    else:
        with torch.no_grad():
            parts = [checked(w[i : i + PREDICTOR_CHUNK]) for i in range(0, n, PREDICTOR_CHUNK)]
        f_hat = torch.cat([torch.as_tensor(p[0], dtype=DTYPE).reshape(-1) for p in parts])
        flags = torch.cat([torch.as_tensor(p[1]).reshape(-1) for p in parts])
    info: dict[str, Any] = {
        "type": "rigid_body+gp",
        "inputs": "reference x, y and estimated coil/metrology pose",
    }
    if isinstance(spec, (str, os.PathLike)):
        info["predictor"] = str(spec)
    elif hasattr(spec, "path"):
        info["predictor"] = str(spec.path)
    if flags is not None:
        info["out_of_domain_fraction"] = float(flags.double().mean())
    if not bool(torch.isfinite(f_hat).all()):
        raise NapasError(f"{where}: the feedforward predictor returned non-finite values")
    return -f_hat, info


# ---------------------------------------------------------------------- compensation
CompensationFunction = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def preload_predictors(specs: list[FeedforwardSpec]) -> list[FeedforwardSpec]:
    """``specs`` with every predictor file path loaded once (the same path: one load), so
    the GP and its compensation come from one :class:`~napas_gpt.export.LoadedPredictor`."""
    loaded: dict[str, LoadedPredictor] = {}
    out = []
    for spec in specs:
        if isinstance(spec, (str, os.PathLike)) and not (
            isinstance(spec, str) and spec == "oracle"
        ):
            key = str(spec)
            if key not in loaded:
                loaded[key] = load_feedforward_predictor(spec)
            spec = loaded[key]
        out.append(spec)
    return out


def compensation_function(source: Any, where: str) -> CompensationFunction | None:
    """``ref (T, 24) -> (u_comp (T, 6), out_of_domain (T,))`` numpy, from ``source``:
    None; a predictor artifact (path or loaded) exported with a compensation (its own
    function); a :class:`~napas_gpt.export.compensation.CompensationSpec` (the literal
    evaluator); or such a callable."""
    if source is None:
        return None
    if isinstance(source, (str, os.PathLike)):
        source = load_feedforward_predictor(source)
    if isinstance(source, LoadedPredictor):
        if not source.has_compensation:
            raise NapasError(
                f"{where}: predictor {source.path} was exported without a compensation"
            )
        return source.compensation_checked
    if isinstance(source, CompensationSpec):
        spec = source

        def literal(ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            u, ood = reference_compensation(spec, ref)
            return u.numpy(), ood.numpy()

        return literal
    if callable(source):
        return source
    raise NapasError(
        f"{where}: compensation must be None, 'auto', a predictor file or loaded predictor,"
        f" a CompensationSpec or a callable, got {type(source).__name__}"
    )


def _auto_source(spec: FeedforwardSpec) -> Any:
    """The compensation an element's feedforward artifact carries ("auto"), or None."""
    if isinstance(spec, LoadedPredictor) and spec.has_compensation:
        return spec
    return None


def feedforward_compensation(
    compensation: Any, specs: list[FeedforwardSpec], signals: np.ndarray, where: str
) -> tuple[Tensor | None, list[dict[str, Any]]]:
    """The compensation wrench (B, T, 6) of every batch element (None if no element has
    one) and each element's description.

    ``compensation``: one source for all elements or a sequence of sources, one per
    element: ``"auto"`` (the element's predictor artifact's own, if it has one), None,
    or a :func:`compensation_function` source; ``signals`` (B, T, 24) the reference.
    """
    n_batch = len(specs)
    if isinstance(compensation, (list, tuple)):
        if len(compensation) not in (1, n_batch):
            raise NapasError(
                f"{where}: {len(compensation)} compensation sources for a batch of {n_batch}"
            )
        sources = list(compensation) * (n_batch if len(compensation) == 1 else 1)
    else:
        sources = [compensation] * n_batch
    sources = [
        _auto_source(spec) if isinstance(src, str) and src == "auto" else src
        for src, spec in zip(sources, specs)
    ]
    if all(s is None for s in sources):
        return None, [{} for _ in specs]
    cache: dict[int, CompensationFunction | None] = {}
    rows, infos = [], []
    for b, source in enumerate(sources):
        if id(source) not in cache:
            cache[id(source)] = compensation_function(source, where)
        fn = cache[id(source)]
        if fn is None:
            rows.append(np.zeros(signals.shape[1:-1] + (6,)))
            infos.append({})
            continue
        u, ood = fn(np.array(signals[b], dtype=np.float64))  # a writable copy
        u = np.asarray(u, dtype=np.float64)
        if u.shape != signals.shape[1:-1] + (6,) or not np.isfinite(u).all():
            raise NapasError(f"{where}: the compensation returned a bad or non-finite wrench")
        rows.append(u)
        label = getattr(source, "path", None) or type(source).__name__
        infos.append(
            {
                "source": str(label),
                "out_of_domain_fraction": float(np.mean(np.asarray(ood, dtype=bool))),
            }
        )
    return torch.as_tensor(np.stack(rows), dtype=DTYPE), infos
