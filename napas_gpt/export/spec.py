"""The predictor spec: a plain, framework-free description of a GP posterior-mean predictor.

A :class:`PredictorSpec` is what the GP stage hands to the exporters. It holds only
numbers, strings and lists (no gpytorch objects), so it can be saved with
``torch.save(spec.to_dict())`` and read back with ``torch.load(..., weights_only=True)``.

Kernel (paper eq. 9) in standardised coordinates ``z = (w - input_mean) / input_scale``,
with ``s = input_scale``::

    k(z, z') = sigma1^2 exp( -1/2 sum_v ((z_v - z'_v) / lambda_v)^2
                             - sum_v sin^2(pi (z_v - z'_v) s_v / p) / (2 lambda_sin^2) )
               + sum_{v in {0, 1}} sigma_v^2 (z_v - c_v) (z'_v - c_v)

The periodic term (all 8 inputs, physical period ``p`` in metres) exists only for
``kernel="linear_rbf_periodic"``; the linear term (dims 0 and 1, i.e. ``x_T_M`` and
``y_T_M``) only for ``"linear_rbf"`` and ``"linear_rbf_periodic"``. The predictor is::

    prediction(w) = output_mean + sum_m weights_m k(z(w), Z_m)

This module holds the spec, its validation and its file format (:func:`save_spec`,
:func:`load_spec`); :mod:`napas_gpt.export.oracle` evaluates it literally.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from napas_gpt.data.dataset import INPUT_NAMES, INPUT_UNITS
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation import CompensationSpec, check_box
from napas_gpt.gp.posterior import PosteriorFields
from napas_gpt.io import atomic_path, first_line

KERNELS: tuple[str, ...] = ("rbf", "linear_rbf", "linear_rbf_periodic")
"""Supported kernel names."""

N_INPUTS = 8
LINEAR_DIMS: tuple[int, ...] = (0, 1)
"""Input dimensions of the linear kernel term (``x_T_M``, ``y_T_M``)."""

SPEC_FORMAT = "napas_gpt.predictor_spec"
SPEC_VERSION = 1

_ARRAY_FIELDS: tuple[str, ...] = (
    "input_mean",
    "input_scale",
    "inducing",
    "weights",
    "rbf_lengthscale",
    "linear_variance",
    "linear_offset",
    "variance_matrix",
    "domain_low",
    "domain_high",
)
_FLOAT_FIELDS: tuple[str, ...] = (
    "output_mean",
    "outputscale",
    "period",
    "periodic_lengthscale",
    "std_threshold",
    "clamp",
)


def as_array(value: Any, name: str) -> np.ndarray:
    """Convert a tensor / array / list to a float64 numpy array (copy)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().double().numpy()
    try:
        return np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise NapasError(f"predictor spec field {name} is not numeric ({err})") from None


def input_rows(w: Any, what: str) -> np.ndarray:
    """``w`` as a C-contiguous float64 (B, 8) array (no copy if it already is one); a
    NapasError naming ``what`` for any other shape."""
    arr = np.ascontiguousarray(np.asarray(w, dtype=np.float64))
    if arr.ndim != 2 or arr.shape[1] != N_INPUTS:
        raise NapasError(f"{what} expects inputs of shape (B, {N_INPUTS}), got {arr.shape}")
    return arr


def _to_float(value: Any, name: str) -> float:
    if isinstance(value, (torch.Tensor, np.ndarray)):
        if (value.numel() if isinstance(value, torch.Tensor) else value.size) != 1:
            raise NapasError(
                f"predictor spec field {name} must be a scalar, got shape {tuple(value.shape)}"
            )
        value = value.item()
    if isinstance(value, bool):
        raise NapasError(f"predictor spec field {name} must be a number, got bool")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise NapasError(f"predictor spec field {name} must be a number, got {value!r}") from None


def _check_json_value(value: Any, where: str) -> None:
    """Metadata must be JSON-able: str, int, finite float, bool, None, lists and dicts thereof."""
    if value is None or isinstance(value, (str, bool, int)):
        return
    if isinstance(value, float):
        if not math.isfinite(value):
            raise NapasError(f"predictor spec metadata {where} is not finite ({value})")
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_json_value(item, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                raise NapasError(f"predictor spec metadata {where} has a non-string key {key!r}")
            _check_json_value(item, f"{where}.{key}")
        return
    raise NapasError(
        f"predictor spec metadata {where} has unsupported type {type(value).__name__}"
        " (use str, int, float, bool, list or dict)"
    )


def _plain_metadata(value: Any) -> Any:
    """Copy metadata, turning numpy scalars / tuples into plain Python values."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain_metadata(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain_metadata(v) for k, v in value.items()}
    return value


@dataclass(kw_only=True)
class PredictorSpec(PosteriorFields):
    """A GP posterior-mean predictor in plain numbers (see the module docstring).

    The posterior numbers are those of :class:`~napas_gpt.gp.posterior.PosteriorFields`
    (``input_scale > 0``, ``M >= 1``; the linear term on :data:`LINEAR_DIMS`, so
    ``linear_variance`` (2,) ``>= 0`` and ``linear_offset`` (2,)). Arrays are stored as
    float64 numpy arrays; tensors, arrays or nested lists are accepted and converted. The
    spec validates itself on construction (:meth:`validate`); bad values raise
    :class:`~napas_gpt.errors.NapasError`.

    Attributes:
        domain_low, domain_high: (8,) physical training-domain box (``low <= high``).
        clamp: N, bound on ``|output|`` (``> 0``).
        std_threshold: N, given exactly when ``variance_matrix`` is.
        input_names, input_units: must equal :data:`INPUT_NAMES` / :data:`INPUT_UNITS`.
        metadata: JSON-able dict (``package_version``, ``dataset_sha256``, ``model``,
            ``hyperparameters``, ``created``, ...).
        compensation: optional :class:`~napas_gpt.export.compensation.CompensationSpec`
            (or its dict) exported next to the GP; None: a GP-only predictor, as before.
    """

    domain_low: np.ndarray
    domain_high: np.ndarray
    clamp: float
    std_threshold: float | None = None
    input_names: list[str] = field(default_factory=lambda: list(INPUT_NAMES))
    input_units: list[str] = field(default_factory=lambda: list(INPUT_UNITS))
    metadata: dict[str, Any] = field(default_factory=dict)
    compensation: CompensationSpec | None = None

    def __post_init__(self) -> None:
        if isinstance(self.compensation, dict):
            self.compensation = CompensationSpec.from_dict(self.compensation)
        if self.compensation is not None and not isinstance(self.compensation, CompensationSpec):
            raise NapasError(
                "predictor spec field compensation must be a CompensationSpec, a dict or None,"
                f" got {type(self.compensation).__name__}"
            )
        for name in _ARRAY_FIELDS:
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, as_array(value, name))
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, _to_float(value, name))
        self.input_names = list(self.input_names)
        self.input_units = list(self.input_units)
        if not isinstance(self.metadata, dict):
            raise NapasError(
                f"predictor spec field metadata must be a dict, got {type(self.metadata).__name__}"
            )
        self.metadata = _plain_metadata(dict(self.metadata))
        self.validate()

    # ------------------------------------------------------------------ properties
    @property
    def has_linear(self) -> bool:
        """Whether the kernel has the linear term on dims (0, 1)."""
        return self.kernel in ("linear_rbf", "linear_rbf_periodic")

    @property
    def has_periodic(self) -> bool:
        """Whether the kernel has the periodic term."""
        return self.kernel == "linear_rbf_periodic"

    @property
    def has_compensation(self) -> bool:
        """Whether a compensation feedforward is exported next to the GP."""
        return self.compensation is not None

    @property
    def has_variance(self) -> bool:
        """Whether a predictive-variance matrix (and std threshold) is exported."""
        return self.variance_matrix is not None

    # ------------------------------------------------------------------ validation
    def validate(self) -> None:
        """Check kernel name, shapes, finiteness and positivity; raise NapasError if bad."""
        if not isinstance(self.kernel, str) or self.kernel not in KERNELS:
            raise NapasError(
                f"predictor spec kernel must be one of {list(KERNELS)}, got {self.kernel!r}"
            )
        if self.input_names != list(INPUT_NAMES):
            raise NapasError(
                f"predictor spec input_names must be the canonical order {list(INPUT_NAMES)},"
                f" got {self.input_names}"
            )
        if self.input_units != list(INPUT_UNITS):
            raise NapasError(
                f"predictor spec input_units must be {list(INPUT_UNITS)}, got {self.input_units}"
            )
        if self.inducing.ndim != 2 or self.inducing.shape[1] != N_INPUTS:
            raise NapasError(
                f"predictor spec field inducing must have shape (M, {N_INPUTS}),"
                f" got {self.inducing.shape}"
            )
        m = self.inducing.shape[0]
        if m == 0:
            raise NapasError("predictor spec has no inducing points (inducing has M=0 rows)")
        per_input = ("input_mean", "input_scale", "rbf_lengthscale", "domain_low", "domain_high")
        shapes: dict[str, tuple[int, ...]] = {name: (N_INPUTS,) for name in per_input}
        shapes["weights"] = (m,)
        linear, periodic = self.has_linear, self.has_periodic
        optional = {
            "linear_variance": (linear, (len(LINEAR_DIMS),)),
            "linear_offset": (linear, (len(LINEAR_DIMS),)),
            "period": (periodic, ()),
            "periodic_lengthscale": (periodic, ()),
        }
        for name, (needed, shape) in optional.items():
            present = getattr(self, name) is not None
            if needed and not present:
                raise NapasError(f"predictor spec kernel {self.kernel!r} needs field {name}")
            if present and not needed:
                raise NapasError(
                    f"predictor spec field {name} is set but kernel {self.kernel!r} does not use it"
                )
            if present and shape:
                shapes[name] = shape
        if (self.variance_matrix is None) != (self.std_threshold is None):
            raise NapasError(
                "predictor spec fields variance_matrix and std_threshold must be given together"
            )
        if self.variance_matrix is not None:
            shapes["variance_matrix"] = (m, m)
        for name, shape in shapes.items():
            arr = getattr(self, name)
            if arr.shape != shape:
                raise NapasError(
                    f"predictor spec field {name} must have shape {shape}, got {arr.shape}"
                )
        for name in _ARRAY_FIELDS + _FLOAT_FIELDS:
            value = getattr(self, name)
            if value is None:
                continue
            arr = np.asarray(value, dtype=np.float64)
            if np.isnan(arr).any():
                raise NapasError(f"predictor spec has NaN in {name}")
            if not np.isfinite(arr).all():
                raise NapasError(f"predictor spec has a non-finite value in {name}")
        positive = ["input_scale", "rbf_lengthscale", "outputscale", "clamp"]
        positive += ["period", "periodic_lengthscale", "std_threshold"]
        for name in positive:
            value = getattr(self, name)
            if value is not None and not (np.asarray(value) > 0).all():
                raise NapasError(f"predictor spec field {name} must be > 0, got {value}")
        if self.linear_variance is not None and (self.linear_variance < 0).any():
            raise NapasError(
                f"predictor spec field linear_variance must be >= 0, got {self.linear_variance}"
            )
        what = "predictor spec domain_low > domain_high for input"
        check_box(self.domain_low, self.domain_high, INPUT_NAMES, what)
        _check_json_value(self.metadata, "metadata")

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain dict (float64 tensors, floats, strings, lists, None) for ``torch.save``.

        Loadable with ``torch.load(path, weights_only=True)``.
        """
        out: dict[str, Any] = {
            "spec_format": SPEC_FORMAT,
            "spec_version": SPEC_VERSION,
            "kernel": self.kernel,
            "input_names": list(self.input_names),
            "input_units": list(self.input_units),
            "metadata": json.loads(json.dumps(self.metadata)),
        }
        for name in _ARRAY_FIELDS:
            value = getattr(self, name)
            out[name] = None if value is None else torch.tensor(value, dtype=torch.float64)
        for name in _FLOAT_FIELDS:
            value = getattr(self, name)
            out[name] = None if value is None else float(value)
        if self.compensation is not None:  # absent key: readable by older napas_gpt
            out["compensation"] = self.compensation.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PredictorSpec:
        """Inverse of :meth:`to_dict` (also accepts numpy arrays or lists)."""
        if not isinstance(data, dict):
            raise NapasError(f"predictor spec must be a dict, got {type(data).__name__}")
        fmt = data.get("spec_format", SPEC_FORMAT)
        if fmt != SPEC_FORMAT:
            raise NapasError(f"predictor spec has spec_format {fmt!r}, expected {SPEC_FORMAT!r}")
        version = data.get("spec_version", SPEC_VERSION)
        if version != SPEC_VERSION:
            raise NapasError(
                f"predictor spec has spec_version {version!r}; this napas_gpt reads {SPEC_VERSION}"
            )
        names = [f for f in cls.__dataclass_fields__ if f in data]
        unknown = sorted(
            set(data) - set(cls.__dataclass_fields__) - {"spec_format", "spec_version"}
        )
        if unknown:
            raise NapasError(f"predictor spec has unknown fields {unknown}")
        required = [
            f
            for f, fld in cls.__dataclass_fields__.items()
            if fld.default is MISSING and fld.default_factory is MISSING
        ]
        missing = [f for f in required if f not in data]
        if missing:
            raise NapasError(f"predictor spec is missing fields {missing}")
        return cls(**{name: data[name] for name in names})

    def hyperparameters(self) -> dict[str, Any]:
        """Kernel hyperparameters as plain JSON-able values (standardised units, p in m)."""
        hp: dict[str, Any] = {
            "outputscale": self.outputscale,
            "rbf_lengthscale": self.rbf_lengthscale.tolist(),
        }
        if self.has_periodic:
            hp["period"] = self.period
            hp["periodic_lengthscale"] = self.periodic_lengthscale
        if self.has_linear:
            assert self.linear_variance is not None and self.linear_offset is not None
            hp["linear_variance"] = self.linear_variance.tolist()
            hp["linear_offset"] = self.linear_offset.tolist()
        return hp


# ---------------------------------------------------------------------- file I/O
def save_spec(spec: PredictorSpec, path: str | os.PathLike[str]) -> Path:
    """Write ``spec.to_dict()`` with ``torch.save`` (atomically); return the path."""
    spec.validate()
    buf = io.BytesIO()
    torch.save(spec.to_dict(), buf)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return Path(path)


def open_checked_zip(path: str | os.PathLike[str], what: str) -> zipfile.ZipFile:
    """Open a torch zip archive after checking every member's CRC.

    Missing, truncated, non-zip or corrupted files raise NapasError naming ``what`` and
    the file. The caller closes the returned archive.
    """
    path = Path(path)
    if path.is_dir():
        raise NapasError(f"{what} {path} is a folder, not a file")
    if not path.is_file():
        raise NapasError(f"{what} {path} does not exist")
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError) as err:
        raise NapasError(f"{what} {path} is truncated or not a zip archive ({err})") from None
    try:
        bad = zf.testzip()
    except Exception as err:  # truncated data, bad local headers, bad deflate stream
        zf.close()
        raise NapasError(f"{what} {path} is corrupted ({first_line(err)})") from None
    if bad is not None:
        zf.close()
        raise NapasError(f"{what} {path} is corrupted (CRC mismatch in member {bad})")
    return zf


def load_spec(path: str | os.PathLike[str]) -> PredictorSpec:
    """Read a spec written by :func:`save_spec` (``weights_only=True``: no code is run)."""
    path = Path(path)
    with open_checked_zip(path, "predictor spec file") as zf:
        scripted = any("/code/" in name or name.endswith("constants.pkl") for name in zf.namelist())
    if scripted:
        raise NapasError(
            f"predictor spec file {path} is an exported TorchScript predictor (predictor.pt), "
            "not a predictor_spec.pt: give the training run's predictor_spec.pt or its folder"
        )
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, bad pickle, disallowed global ...
        raise NapasError(
            f"predictor spec file {path} is corrupted or not a spec ({first_line(err)})"
        ) from None
    try:
        return PredictorSpec.from_dict(data)
    except NapasError as err:
        raise NapasError(f"{path}: {err}") from None
