"""The ``meta.json`` stored in every exported predictor: what it holds, and its check on load.

Every artifact (TorchScript, torch.export, C, a spec run in torch) carries it: kernel,
hyperparameters, input order and units, standardisation, domain box, clamp, versions and
the dataset hash; with a compensation, ``has_compensation: true`` and the exported compensation spec
(:mod:`napas_gpt.export.compensation`: terms, reference box, clamp, the effects left out).
Loaders accept only ``format_version`` :data:`META_FORMAT_VERSION` and
the canonical input layout (:data:`~napas_gpt.data.dataset.INPUT_NAMES`).
"""

from __future__ import annotations

import json
from typing import Any

import napas_gpt
from napas_gpt.data.dataset import INPUT_NAMES, INPUT_UNITS
from napas_gpt.errors import NapasError
from napas_gpt.export.spec import N_INPUTS, PredictorSpec

__all__ = ["META_FORMAT", "META_FORMAT_VERSION", "check_meta", "export_meta", "parse_meta"]

META_FORMAT = "napas_gpt.predictor"
META_FORMAT_VERSION = 1
"""``meta.json`` ``format_version`` written by this package; loaders accept only this."""


def export_meta(spec: PredictorSpec, fmt: str, **extra: Any) -> dict[str, Any]:
    """The ``meta.json`` stored in every exported predictor (JSON-able dict)."""
    md = spec.metadata
    meta: dict[str, Any] = {
        "format": META_FORMAT,
        "format_version": META_FORMAT_VERSION,
        "artifact": fmt,
        "kernel": spec.kernel,
        "hyperparameters": spec.hyperparameters(),
        "input_names": list(spec.input_names),
        "input_units": list(spec.input_units),
        "input_mean": spec.input_mean.tolist(),
        "input_scale": spec.input_scale.tolist(),
        "standardisation": "z = (w - input_mean) / input_scale",
        "output_mean": spec.output_mean,
        "output": "F_z disturbance feedforward [N], clamped to +-clamp",
        "domain_low": spec.domain_low.tolist(),
        "domain_high": spec.domain_high.tolist(),
        "clamp": spec.clamp,
        "has_variance": spec.has_variance,
        "std_threshold": spec.std_threshold,
        "n_inducing": spec.n_inducing,
        "package_version": str(md.get("package_version", napas_gpt.__version__)),
        "exporter_version": napas_gpt.__version__,
        "dataset_sha256": str(md.get("dataset_sha256", "unknown")),
        "model": str(md.get("model", "unknown")),
        "metadata": json.loads(json.dumps(md)),
    }
    if spec.compensation is not None:  # absent: a GP-only artifact, byte-identical to before
        meta["has_compensation"] = True
        meta["compensation"] = spec.compensation.to_dict()
    meta.update(extra)
    return meta


def check_meta(meta: Any, source: str) -> dict[str, Any]:
    """Verify a loaded ``meta.json``: format, ``format_version`` and input layout.

    ``source`` names the file in the error message.
    """
    if not isinstance(meta, dict):
        raise NapasError(f"{source}: meta.json is not a JSON object")
    if meta.get("format") != META_FORMAT:
        raise NapasError(
            f"{source}: meta.json format is {meta.get('format')!r}, expected {META_FORMAT!r}"
        )
    version = meta.get("format_version")
    if version != META_FORMAT_VERSION:
        raise NapasError(
            f"{source}: incompatible format_version {version!r}"
            f" (this napas_gpt reads version {META_FORMAT_VERSION}; re-export the predictor)"
        )
    if meta.get("input_names") != list(INPUT_NAMES):
        raise NapasError(
            f"{source}: input layout {meta.get('input_names')!r} is not the expected"
            f" {N_INPUTS} inputs {list(INPUT_NAMES)}"
        )
    if meta.get("input_units") != list(INPUT_UNITS):
        raise NapasError(
            f"{source}: input units {meta.get('input_units')!r} are not {list(INPUT_UNITS)}"
        )
    return meta


def parse_meta(text: str | bytes, source: str) -> dict[str, Any]:
    """Parse and :func:`check_meta` a ``meta.json`` payload."""
    try:
        meta = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise NapasError(f"{source}: meta.json is not valid JSON ({err})") from None
    return check_meta(meta, source)
