"""Torch predictors: an eager ``nn.Module``, TorchScript (``.pt``) and torch.export (``.pt2``).

Real-time API
-------------
Every exported predictor maps a batch ``w`` of shape ``(B, 8)`` (inputs in the canonical
order :data:`~napas_gpt.export.spec.INPUT_NAMES`, SI units, any float dtype; computed in
float64) to the F_z feedforward in N:

* ``y = module(w)`` -- shape ``(B,)``, clamped to ``[-clamp, clamp]``; a row with a
  non-finite input gives ``y = 0`` (a NaN never reaches the actuator).
* ``y, ood = module.forward_checked(w)`` -- the same ``y`` plus a bool ``(B,)`` flag that
  is true where the input is outside the training-domain box ``[domain_low, domain_high]``,
  non-finite, or (when the spec exported a ``variance_matrix``) where the latent
  predictive std exceeds ``std_threshold``. A real-time loop should apply ``y`` and treat
  ``ood`` as "do not trust the model here" (e.g. fade the feedforward out, log, alarm).
* ``module.predictive_std(w)`` -- the latent predictive std (only with a variance matrix).

File formats (both load with plain ``torch``, without napas_gpt or gpytorch):

* ``save_torchscript`` -> ``predictor.pt``: ``m = torch.jit.load(path)``; ``m(w)``,
  ``m.forward_checked(w)``, ``m.predictive_std(w)``.
* ``save_torch_export`` -> ``predictor.pt2``: ``f = torch.export.load(path).module()``;
  ``y, ood = f(w)`` (or just ``y = f(w)`` when saved with ``checked=False``).

Both carry ``meta.json`` (kernel, hyperparameters, input order and units,
standardisation, domain box, clamp, package version, dataset hash, format version);
``meta["outputs"]`` lists what the callable returns. Use :func:`load_torchscript`,
:func:`load_torch_export` or :func:`load_predictor` to read them with validation: a
truncated or corrupted file, an incompatible ``format_version`` or a foreign input layout
raises :class:`~napas_gpt.errors.NapasError`, and nothing in the file is unpickled.
"""

import io
import json
import os
import re
import warnings
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
from torch import Tensor, nn

from napas_gpt.errors import NapasError
from napas_gpt.export.spec import (
    N_INPUTS,
    PredictorSpec,
    fold_constants,
    open_checked_zip,
    parse_meta,
)
from napas_gpt.io import atomic_path

DEFAULT_MAX_BATCH = 1 << 20
"""Upper bound of the dynamic batch dimension of the ``.pt2`` export."""

_META_NAME = "meta.json"


class GPMeanPredictor(nn.Module):
    """Fast float64 GP posterior-mean predictor built from a :class:`PredictorSpec`.

    Buffers only (no parameters); scriptable with ``torch.jit.script`` and exportable with
    ``torch.export``. The stationary part is ``exp([g(w), c0(w)] @ GT + b) @ weights`` with
    one matmul (see :class:`~napas_gpt.export.spec.FoldedPredictor`); the linear part is a
    dot product with precomputed coefficients. See the module docstring for the API.
    """

    periodic: Final[bool]
    linear: Final[bool]
    has_variance: Final[bool]
    n_inputs: Final[int]
    omega: float
    output_mean: float
    clamp: float
    var_threshold: float

    def __init__(self, spec: PredictorSpec) -> None:
        super().__init__()
        f = fold_constants(spec)
        self.periodic = f.periodic
        self.linear = f.linear
        self.has_variance = f.variance_matrix is not None
        self.n_inputs = N_INPUTS
        self.omega = float(f.omega)
        self.output_mean = float(f.output_mean)
        self.clamp = float(f.clamp)
        self.var_threshold = float(f.var_threshold) if self.has_variance else 0.0

        def buf(name: str, value: np.ndarray) -> None:
            self.register_buffer(
                name, torch.tensor(np.ascontiguousarray(value), dtype=torch.float64)
            )

        buf("rbf_shift", f.rbf_shift)
        buf("rbf_inv", f.rbf_inv)
        buf("input_mean", f.input_mean)
        # Augmented (F + 1, M): the last row multiplies c0(w) = -|u|^2 / 2.
        gt = np.concatenate([f.G.T, np.ones((1, f.n_inducing))], axis=0)
        buf("GT", gt)
        buf("b", f.b)
        buf("weights", f.weights)
        buf("lin_shift", f.lin_shift)
        buf("lin_coef", f.lin_coef)
        buf("lin_basis", f.lin_basis)
        buf("domain_low", f.domain_low)
        buf("domain_high", f.domain_high)
        vm = f.variance_matrix if f.variance_matrix is not None else np.zeros((0, 0))
        buf("variance_matrix", vm)

    def _check(self, w: Tensor) -> Tensor:
        if w.dim() != 2 or w.size(1) != self.n_inputs:
            raise RuntimeError(
                "predictor expects inputs of shape (B, 8), got " + str(list(w.shape))
            )
        return w.to(torch.float64)

    def _exponents(self, w: Tensor) -> Tensor:
        u = (w - self.rbf_shift) * self.rbf_inv
        c0 = -0.5 * (u * u).sum(dim=1, keepdim=True)
        if self.periodic:
            theta = (w - self.input_mean) * self.omega
            g = torch.cat([u, torch.cos(theta), torch.sin(theta), c0], dim=1)
        else:
            g = torch.cat([u, c0], dim=1)
        return torch.addmm(self.b, g, self.GT)

    def _raw_mean(self, w: Tensor, k: Tensor) -> Tensor:
        y = torch.mv(k, self.weights) + self.output_mean
        if self.linear:
            y = y + torch.mv(w[:, :2] - self.lin_shift, self.lin_coef)
        return y

    def _finish(self, y: Tensor) -> Tensor:
        return torch.nan_to_num(torch.clamp(y, -self.clamp, self.clamp), nan=0.0)

    def _variance(self, w: Tensor, k: Tensor) -> Tensor:
        if self.linear:
            k = k + torch.mm(w[:, :2] - self.lin_shift, self.lin_basis)
        return (torch.mm(k, self.variance_matrix) * k).sum(dim=1)

    def forward(self, w: Tensor) -> Tensor:
        """Clamped posterior mean (B,) for inputs ``w`` (B, 8); non-finite rows give 0."""
        w = self._check(w)
        k = torch.exp(self._exponents(w))
        return self._finish(self._raw_mean(w, k))

    @torch.jit.export
    def forward_checked(self, w: Tensor) -> tuple[Tensor, Tensor]:
        """``(y, out_of_domain)``: clamped mean (B,) and bool flag (B,) (see module doc)."""
        w = self._check(w)
        k = torch.exp(self._exponents(w))
        y = self._finish(self._raw_mean(w, k))
        ood = ((w < self.domain_low) | (w > self.domain_high)).any(dim=1)
        ood = ood | ~torch.isfinite(w).all(dim=1)
        if self.has_variance:
            ood = ood | (self._variance(w, k) > self.var_threshold)
        return y, ood

    @torch.jit.export
    def predictive_std(self, w: Tensor) -> Tensor:
        """Latent predictive std (B,); raises if the spec had no variance matrix."""
        if not self.has_variance:
            raise RuntimeError("this predictor was exported without a variance matrix")
        w = self._check(w)
        k = torch.exp(self._exponents(w))
        return torch.sqrt(torch.clamp(self._variance(w, k), min=0.0))


class _CheckedForward(nn.Module):
    """``forward = predictor.forward_checked`` (torch.export exports ``forward`` only)."""

    def __init__(self, predictor: GPMeanPredictor) -> None:
        super().__init__()
        self.predictor = predictor

    def forward(self, w: Tensor) -> tuple[Tensor, Tensor]:
        return self.predictor.forward_checked(w)


# ---------------------------------------------------------------------- warnings
_DEPRECATION = r"`torch\.jit\.(script|save|load)` is deprecated"


@contextmanager
def _quiet_torchscript() -> Iterator[None]:
    """Silence torch>=2.13's TorchScript DeprecationWarnings inside our own calls only."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_DEPRECATION, category=DeprecationWarning)
        yield


# ---------------------------------------------------------------------- archive checks
def _archive_prefix(zf: zipfile.ZipFile, path: Path, what: str) -> str:
    """Common top-level folder of a torch zip archive (``'<name>/'``)."""
    names = zf.namelist()
    tops = {n.split("/", 1)[0] for n in names}
    if len(tops) != 1 or not all("/" in n for n in names):
        raise NapasError(f"{what} {path} is not a {what} archive (unexpected layout)")
    return tops.pop() + "/"


def _read_meta(zf: zipfile.ZipFile, prefix: str, path: Path, what: str) -> dict[str, Any]:
    name = prefix + "extra/" + _META_NAME
    if name not in zf.namelist():
        raise NapasError(f"{what} {path} has no meta.json (not written by napas_gpt?)")
    meta = parse_meta(zf.read(name), f"{what} {path}")
    return meta


def _first_line(err: BaseException) -> str:
    lines = [ln.strip() for ln in str(err).strip().splitlines() if ln.strip()]
    text = lines[0] if lines else ""
    return f"{type(err).__name__}: {text}"[:300]


# ---------------------------------------------------------------------- TorchScript
def save_torchscript(spec: PredictorSpec, path: str | os.PathLike[str]) -> Path:
    """Script :class:`GPMeanPredictor` and write it (atomically) with ``meta.json``."""
    module = GPMeanPredictor(spec).eval()
    meta = _meta(spec, "torchscript", ["y"], checked_method="forward_checked")
    buf = io.BytesIO()  # in memory: the archive folder is "archive/", not the temp name
    with _quiet_torchscript():
        scripted = torch.jit.script(module)
        torch.jit.save(scripted, buf, _extra_files={_META_NAME: json.dumps(meta)})
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return Path(path)


def load_torchscript(path: str | os.PathLike[str]) -> tuple[torch.jit.ScriptModule, dict[str, Any]]:
    """Load a ``.pt`` written by :func:`save_torchscript`; return ``(module, meta)``.

    The archive (CRC, layout, ``meta.json`` format/version/input layout) is checked
    before TorchScript deserialisation; failures raise NapasError naming the file.
    """
    path = Path(path)
    what = "TorchScript predictor"
    with open_checked_zip(path, what) as zf:
        prefix = _archive_prefix(zf, path, what)
        names = set(zf.namelist())
        if not any(n.startswith(prefix + "code/") for n in names):
            raise NapasError(f"{what} {path} is not a TorchScript archive (no code/)")
        meta = _read_meta(zf, prefix, path, what)
    if meta.get("artifact") != "torchscript":
        raise NapasError(
            f"{what} {path} holds a {meta.get('artifact')!r} artifact, not torchscript"
        )
    try:
        with _quiet_torchscript():
            module = torch.jit.load(str(path), map_location="cpu")
    except Exception as err:
        raise NapasError(f"{what} {path} could not be loaded ({_first_line(err)})") from None
    return module, meta


# ---------------------------------------------------------------------- torch.export
def save_torch_export(
    spec: PredictorSpec,
    path: str | os.PathLike[str],
    *,
    checked: bool = True,
    max_batch: int = DEFAULT_MAX_BATCH,
) -> Path:
    """Export with ``torch.export`` (dynamic batch ``1..max_batch``) and save atomically.

    With ``checked`` (default) the program returns ``(y, out_of_domain)`` like
    :meth:`GPMeanPredictor.forward_checked`; otherwise just ``y``.
    """
    if max_batch < 2:
        raise NapasError(f"save_torch_export max_batch must be >= 2, got {max_batch}")
    predictor = GPMeanPredictor(spec).eval()
    module: nn.Module = _CheckedForward(predictor) if checked else predictor
    outputs = ["y", "out_of_domain"] if checked else ["y"]
    meta = _meta(spec, "torch_export", outputs, max_batch=max_batch)
    # Trace with B=2 (sizes 0/1 would be specialised); Dim(min=1) keeps B=1 valid.
    example = torch.tensor(
        np.stack([(spec.domain_low + spec.domain_high) / 2] * 2), dtype=torch.float64
    )
    batch = torch.export.Dim("batch", min=1, max=max_batch)
    with torch.no_grad():
        program = torch.export.export(module, (example,), dynamic_shapes={"w": {0: batch}})
    buf = io.BytesIO()
    torch.export.save(program, buf, extra_files={_META_NAME: json.dumps(meta)})
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return Path(path)


_SAFE_MEMBER = re.compile(
    r"^(archive_format|archive_version|byteorder|\.data/version|\.data/serialization_id"
    r"|models/model\.json|data/sample_inputs/model\.pt"
    r"|data/weights/(model_weights_config\.json|weight_\d+)"
    r"|data/constants/(model_constants_config\.json|tensor_\d+)"
    r"|extra/meta\.json)$"
)


def _check_pt2_archive(zf: zipfile.ZipFile, prefix: str, path: Path, what: str) -> None:
    """Refuse anything torch.export.load would unpickle or run as native code."""
    names = zf.namelist()
    rel = [n[len(prefix) :] for n in names]
    fmt_name = prefix + "archive_format"
    if fmt_name not in names or zf.read(fmt_name).strip() != b"pt2":
        raise NapasError(f"{what} {path} is not a torch.export .pt2 archive")
    for r in rel:
        if not _SAFE_MEMBER.match(r):
            raise NapasError(f"{what} {path} has an unexpected member {r!r}; refusing to load it")
    for cfg in (
        "data/weights/model_weights_config.json",
        "data/constants/model_constants_config.json",
    ):
        if prefix + cfg not in names:
            raise NapasError(f"{what} {path} lacks {cfg}")
        try:
            config = json.loads(zf.read(prefix + cfg))["config"]
        except (ValueError, KeyError, TypeError) as err:
            raise NapasError(f"{what} {path} has an unreadable {cfg} ({err})") from None
        for fqn, entry in config.items():
            if (
                not isinstance(entry, dict)
                or entry.get("use_pickle", True)
                or not re.fullmatch(r"(weight|tensor)_\d+", str(entry.get("path_name", "")))
            ):
                raise NapasError(
                    f"{what} {path} stores {fqn!r} as a pickle; refusing to unpickle it"
                )
    sample = prefix + "data/sample_inputs/model.pt"
    if sample in names:
        try:
            torch.load(io.BytesIO(zf.read(sample)), map_location="cpu", weights_only=True)
        except Exception as err:
            raise NapasError(
                f"{what} {path} has sample inputs that are not plain tensors ({_first_line(err)})"
            ) from None


def load_torch_export(path: str | os.PathLike[str]) -> tuple[Callable[..., Any], dict[str, Any]]:
    """Load a ``.pt2`` written by :func:`save_torch_export`; return ``(callable, meta)``.

    ``callable(w)`` returns what ``meta["outputs"]`` lists: ``(y, out_of_domain)`` by
    default. The archive is checked first (CRC, members, no pickled payloads, meta.json).
    """
    path = Path(path)
    what = "torch.export predictor"
    with open_checked_zip(path, what) as zf:
        prefix = _archive_prefix(zf, path, what)
        _check_pt2_archive(zf, prefix, path, what)
        meta = _read_meta(zf, prefix, path, what)
    if meta.get("artifact") != "torch_export":
        raise NapasError(
            f"{what} {path} holds a {meta.get('artifact')!r} artifact, not torch_export"
        )
    try:
        program = torch.export.load(str(path))
        module = program.module()
    except Exception as err:
        raise NapasError(f"{what} {path} could not be loaded ({_first_line(err)})") from None
    return module, meta


# ---------------------------------------------------------------------- meta
def _meta(spec: PredictorSpec, artifact: str, outputs: list[str], **extra: Any) -> dict[str, Any]:
    from napas_gpt.export.spec import export_meta

    return export_meta(spec, artifact, outputs=outputs, torch_version=torch.__version__, **extra)


# ---------------------------------------------------------------------- uniform loader
@dataclass
class LoadedPredictor:
    """A predictor loaded by :func:`load_predictor`, whatever its format.

    ``predict(W)`` -> clamped ``y`` (B,) and ``predict_checked(W)`` -> ``(y, ood)`` take
    array-likes of shape (B, 8) and return numpy arrays.
    """

    kind: str  # "torchscript" | "torch_export" | "spec" | "c"
    path: Path
    meta: dict[str, Any]
    module: Any
    _predict: Callable[[np.ndarray], np.ndarray]
    _checked: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None

    def _inputs(self, w: Any) -> np.ndarray:
        arr = np.ascontiguousarray(np.asarray(w, dtype=np.float64))
        if arr.ndim != 2 or arr.shape[1] != N_INPUTS:
            raise NapasError(
                f"predictor {self.path} expects inputs of shape (B, {N_INPUTS}), got {arr.shape}"
            )
        return arr

    def predict(self, w: Any) -> np.ndarray:
        """Clamped prediction (B,) for inputs (B, 8)."""
        return self._predict(self._inputs(w))

    def predict_checked(self, w: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(y, out_of_domain)`` for inputs (B, 8)."""
        if self._checked is None:
            raise NapasError(f"predictor {self.path} was exported without the out-of-domain output")
        return self._checked(self._inputs(w))

    __call__ = predict


def _torch_fns(
    fwd: Callable[[Tensor], Any], checked: Callable[[Tensor], Any] | None
) -> tuple[
    Callable[[np.ndarray], np.ndarray], Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None
]:
    def predict(w: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = fwd(torch.from_numpy(w))
        if isinstance(out, (tuple, list)):
            out = out[0]
        return out.numpy()

    if checked is None:
        return predict, None

    def predict_checked(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            y, ood = checked(torch.from_numpy(w))
        return y.numpy(), ood.numpy()

    return predict, predict_checked


def load_predictor(path: str | os.PathLike[str]) -> LoadedPredictor:
    """Load any napas_gpt predictor artifact, dispatching on the suffix.

    * ``.pt2`` -> torch.export program (:func:`load_torch_export`)
    * ``.so`` / ``.dylib`` / ``.dll`` -> compiled C predictor (:class:`~napas_gpt.export.c_export.CPredictor`)
    * ``.pt`` (or anything else) -> TorchScript (:func:`load_torchscript`), or a predictor
      spec saved by :func:`~napas_gpt.export.spec.save_spec` (run by :class:`GPMeanPredictor`)

    Bad files raise NapasError naming the file and the problem.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".pt2":
        fn, meta = load_torch_export(path)
        checked = fn if "out_of_domain" in meta.get("outputs", []) else None
        p, c = _torch_fns(fn, checked)
        return LoadedPredictor("torch_export", path, meta, fn, p, c)
    if suffix in (".so", ".dylib", ".dll"):
        from napas_gpt.export.c_export import CPredictor

        cp = CPredictor(path)
        return LoadedPredictor("c", path, cp.meta, cp, cp.predict_batch, cp.predict_checked_batch)
    open_checked_zip(path, "predictor file").close()
    if _is_spec_archive(path):
        from napas_gpt.export.spec import export_meta, load_spec

        spec = load_spec(path)
        module = GPMeanPredictor(spec).eval()
        p, c = _torch_fns(module, module.forward_checked)
        return LoadedPredictor("spec", path, export_meta(spec, "spec"), module, p, c)
    module, meta = load_torchscript(path)
    p, c = _torch_fns(module, module.forward_checked)
    return LoadedPredictor("torchscript", path, meta, module, p, c)


def _is_spec_archive(path: Path) -> bool:
    """A ``torch.save`` zip (``data.pkl``, no ``code/``) rather than a TorchScript archive."""
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError, ValueError):
        return False
    has_pkl = any(n.endswith("/data.pkl") for n in names)
    has_code = any("/code/" in n for n in names)
    return has_pkl and not has_code
