"""Torch predictors: an eager ``nn.Module``, TorchScript (``.pt``) and torch.export (``.pt2``).

One concept, the torch artifacts of one spec (the GP and its optional compensation travel in
the same file, so they share the writer, the loader and the checks); past 600 lines because
the ``.pt2`` archive holds the compensation as a second program.

Real-time API
-------------
Every exported predictor maps a batch ``w`` of shape ``(B, 8)`` (inputs in the canonical
order :data:`~napas_gpt.data.dataset.INPUT_NAMES`, SI units; computed in float64 -- the
eager and TorchScript modules cast other float dtypes, the ``.pt2`` program requires
float64) to the F_z feedforward in N:

* ``y = module(w)`` -- shape ``(B,)``, clamped to ``[-clamp, clamp]``; a row with a
  non-finite input gives ``y = 0`` (a NaN never reaches the actuator).
* ``y, ood = module.forward_checked(w)`` -- the same ``y`` and a bool ``(B,)`` flag: the
  input is outside the training-domain box ``[domain_low, domain_high]``, non-finite, or
  (with an exported ``variance_matrix``) its latent predictive std exceeds
  ``std_threshold``. Apply ``y``; treat ``ood`` as "do not trust the model here".
* ``module.predictive_std(w)`` -- the latent predictive std (only with a variance matrix).
* With an exported compensation (:mod:`napas_gpt.export.compensation`):
  ``u, ood = module.compensation_checked(ref)`` and ``u = module.compensation(ref)`` map
  the reference signals ``ref`` (B, 24) to the wrench (B, 6) to add to the feedforward;
  in the ``.pt2`` archive the same function is a second program, ``"compensation"``.

A wrong input width raises ``RuntimeError("predictor expects inputs of shape (B, 8), got
[...]")`` (TorchScript re-raises it as ``torch.jit.Error``; the ``.pt2`` program fails its
shape guard ``w.size()[1] == 8``). TorchScript optimises on its first calls (and MKL picks
its kernels, :func:`warm_up_vml`): call the module a few times with one row before a
real-time loop, under ``torch.inference_mode()`` (no autograd bookkeeping per op). One
call costs torch's per-op dispatch; for the lowest latency use the C export
(``docs/benchmarks.md``).

File formats (both load with plain ``torch``, without napas_gpt or gpytorch):
``save_torchscript`` -> ``predictor.pt`` (``m = torch.jit.load(path)``; ``m(w)``,
``m.forward_checked(w)``, ``m.predictive_std(w)``) and ``save_torch_export`` ->
``predictor.pt2`` (``f = torch.export.load(path).module()``; ``y, ood = f(w)``, or ``y =
f(w)`` when saved with ``checked=False``; the compensation program with
:func:`load_torch_export_compensation`). Both carry ``meta.json``
(:func:`~napas_gpt.export.meta.export_meta`; ``meta["outputs"]`` lists what the callable
returns). :func:`load_torchscript`, :func:`load_torch_export` and :func:`load_predictor`
validate on read: a truncated or corrupted file (zip CRCs first), an incompatible
``format_version`` or a foreign input layout raises :class:`~napas_gpt.errors.NapasError`.
Python's pickle never runs on file contents: ``.pt`` files are read by TorchScript's own
restricted deserialiser, and ``.pt2`` archives whose payloads ``torch.export.load`` would
unpickle (pickled weights/constants, non-tensor sample inputs, AOTInductor binaries,
unknown members) are refused before torch sees them.
"""

import io
import json
import math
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
from torch.export.pt2_archive._package import load_pt2, package_pt2  # torch.export.save's own

from napas_gpt.errors import NapasError
from napas_gpt.export.c_export import CPredictor
from napas_gpt.export.compensation import CompensationModule, reference_rows
from napas_gpt.export.folded import fold_constants
from napas_gpt.export.meta import export_meta, parse_meta
from napas_gpt.export.spec import N_INPUTS, PredictorSpec, input_rows, load_spec, open_checked_zip
from napas_gpt.io import atomic_path, first_line

DEFAULT_MAX_BATCH = 1 << 20
"""Upper bound of the dynamic batch dimension of the ``.pt2`` export."""

_META_NAME = "meta.json"


def warm_up_vml() -> None:
    """Call float64 ``sin``, ``cos``, ``exp``, ``log`` and ``sqrt`` once, on one element.

    torch runs these ops through MKL VML, each intra-op thread on its chunk, and oneMKL
    2024.2 (torch's wheels) picks each function's kernel on its first call. Concurrent first
    calls race: one thread can then run a low-accuracy kernel (~26 correct bits, 1e-8
    relative) for its chunk of that one call (pytorch/pytorch#188792). Sine features off by
    1e-8 move the predictor's exponents by as much: a fresh process's first batch was then
    off by up to 3e-10 of its range, over the 1e-10 parity bound. A one-element call is
    single-threaded and settles the choice for every later call; this module runs it on
    import.
    """
    x = torch.ones(1, dtype=torch.float64)
    for op in (torch.sin, torch.cos, torch.exp, torch.log, torch.sqrt):
        op(x)


warm_up_vml()


class GPMeanPredictor(nn.Module):
    """Fast float64 GP posterior-mean predictor built from a :class:`PredictorSpec`.

    Buffers only (no parameters); scriptable with ``torch.jit.script`` and exportable with
    ``torch.export``. See the module docstring for the API.

    The forward pass is written for the smallest number of tensor ops (one B=1 call costs
    mostly per-op dispatch, not arithmetic), with every constant folded at construction
    (:class:`~napas_gpt.export.spec.FoldedPredictor`, ``x = w - rbf_shift``)::

        s = sin(x @ R + c)                     # [sin theta, cos theta, 1] (periodic)
        a = [x, x*x, s] @ GT                   # (B, M) exponents, one matmul; b_m rides
                                               # on the constant sin(pi/2) = 1 column
        y = (x @ lin + c_y) + exp(a) @ weights # linear term and output mean folded
        y = nan_to_num(clamp(y, -clamp, clamp), nan=0)

    i.e. 11 ops for the periodic kernel (the others: ``a = [x, x*x] @ GT + b``). ``x`` is
    formed by one subtraction first (exact for inputs near the centre), so the expanded
    square keeps the cancellation error of :func:`~napas_gpt.export.folded.fold_constants`.
    For batches the ``(B, M)`` block is exponentiated in place: no bias broadcast copy and
    no second ``(B, M)`` allocation (5x less CPU time at B = 10k than ``exp(addmm(...))``).
    """

    periodic: Final[bool]
    linear: Final[bool]
    has_variance: Final[bool]
    n_inputs: Final[int]
    clamp: float
    var_threshold: float

    def __init__(self, spec: PredictorSpec) -> None:
        super().__init__()
        f = fold_constants(spec)
        self.periodic = f.periodic
        self.linear = f.linear
        self.has_variance = f.variance_matrix is not None
        self.n_inputs = N_INPUTS
        self.clamp = float(f.clamp)
        self.var_threshold = float(f.var_threshold) if self.has_variance else 0.0

        def buf(name: str, value: np.ndarray) -> None:
            self.register_buffer(
                name, torch.tensor(np.ascontiguousarray(value), dtype=torch.float64)
            )

        d, m = N_INPUTS, f.n_inducing
        inv = f.rbf_inv
        # exponent a_m = b_m + u . U_m - |u|^2 / 2 + periodic, with u = x * inv
        rows = [inv[:, None] * f.G[:, :d].T, np.repeat((-0.5 * inv * inv)[:, None], m, axis=1)]
        if f.periodic:
            # theta = (w - input_mean) * omega = x * omega + (rbf_shift - input_mean) * omega;
            # sin(theta + pi/2) = cos(theta), so one sin gives both feature blocks.
            phase = (f.rbf_shift - f.input_mean) * f.omega
            # A last column with R = 0, c = pi/2 gives sin(pi/2) = 1 (exactly): GT's last
            # row is then b, and the exponent needs no separate bias add.
            r = np.concatenate([np.eye(d), np.eye(d), np.zeros((d, 1))], axis=1) * f.omega
            buf("R", r)
            buf("c_theta", np.concatenate([phase, phase + math.pi / 2, [math.pi / 2]]))
            rows += [f.G[:, 2 * d : 3 * d].T, f.G[:, d : 2 * d].T, f.b[None, :]]
        else:
            buf("R", np.zeros((d, 0)))
            buf("c_theta", np.zeros(0))
        buf("GT", np.concatenate(rows, axis=0))  # (F, M), F = 16 or 33
        buf("b", f.b)
        buf("weights", f.weights)
        # linear term + output mean: (w[:2] - lin_shift) . lin_coef + output_mean
        lin = np.zeros(d)
        lin[:2] = f.lin_coef
        c_y = f.output_mean + float((f.rbf_shift[:2] - f.lin_shift) @ f.lin_coef)
        buf("lin", lin)
        buf("c_y", np.array([c_y if f.linear else f.output_mean]))
        buf("rbf_shift", f.rbf_shift)
        buf("lin_shift", f.lin_shift)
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
        if w.dtype != torch.float64:
            w = w.to(torch.float64)
        return w

    def _kernel(self, x: Tensor) -> Tensor:
        """``exp(a)`` (B, M) for centred inputs ``x = w - rbf_shift``."""
        if self.periodic:
            s = torch.sin(torch.addmm(self.c_theta, x, self.R))
            return torch.mm(torch.cat([x, x * x, s], dim=1), self.GT).exp_()
        return torch.mm(torch.cat([x, x * x], dim=1), self.GT).add_(self.b).exp_()

    def _mean(self, x: Tensor, k: Tensor) -> Tensor:
        """Clamped mean (B,); NaN (from a non-finite input) -> 0."""
        if self.linear:
            y = torch.addmv(torch.addmv(self.c_y, x, self.lin), k, self.weights)
        else:
            y = torch.addmv(self.c_y, k, self.weights)
        return torch.nan_to_num_(torch.clamp_(y, -self.clamp, self.clamp), nan=0.0)

    def _variance(self, w: Tensor, k: Tensor) -> Tensor:
        if self.linear:
            k = k + torch.mm(w[:, :2] - self.lin_shift, self.lin_basis)
        return (torch.mm(k, self.variance_matrix) * k).sum(dim=1)

    def forward(self, w: Tensor) -> Tensor:
        """Clamped posterior mean (B,) for inputs ``w`` (B, 8); non-finite rows give 0."""
        x = self._check(w) - self.rbf_shift
        return self._mean(x, self._kernel(x))

    @torch.jit.export
    def forward_checked(self, w: Tensor) -> tuple[Tensor, Tensor]:
        """``(y, out_of_domain)``: clamped mean (B,) and bool flag (B,) (see module doc)."""
        w = self._check(w)
        x = w - self.rbf_shift
        k = self._kernel(x)
        y = self._mean(x, k)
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
        k = self._kernel(w - self.rbf_shift)
        return torch.sqrt(torch.clamp(self._variance(w, k), min=0.0))


class GPCompensationPredictor(GPMeanPredictor):
    """:class:`GPMeanPredictor` plus the exported compensation (spec.compensation).

    ``compensation(ref)`` -> ``u_comp`` (B, 6) and ``compensation_checked(ref)`` ->
    ``(u_comp, out_of_domain)`` for the reference signals ``ref`` (B, 24)
    (:class:`~napas_gpt.export.compensation.CompensationModule`).
    """

    def __init__(self, spec: PredictorSpec) -> None:
        super().__init__(spec)
        if spec.compensation is None:
            raise NapasError("GPCompensationPredictor needs a spec with a compensation")
        self.comp = CompensationModule(spec.compensation)

    @torch.jit.export
    def compensation(self, ref: Tensor) -> Tensor:
        """Clamped compensation wrench (B, 6) [N, N m]; non-finite rows give 0."""
        return self.comp.values(ref)

    @torch.jit.export
    def compensation_checked(self, ref: Tensor) -> tuple[Tensor, Tensor]:
        """``(u_comp (B, 6), out_of_domain (B,))`` (the reference-box rule)."""
        return self.comp(ref)


def predictor_module(spec: PredictorSpec) -> GPMeanPredictor:
    """The eager predictor of ``spec``: with its compensation methods when it has one."""
    if spec.compensation is not None:
        return GPCompensationPredictor(spec).eval()
    return GPMeanPredictor(spec).eval()


COMPENSATION_PROGRAM = "compensation"
"""Name of the compensation program inside a ``.pt2`` archive (the GP is ``"model"``)."""
COMPENSATION_OUTPUTS = ["compensation", "compensation_out_of_domain"]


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


def _read_meta(
    zf: zipfile.ZipFile, prefix: str, path: Path, what: str, artifact: str
) -> dict[str, Any]:
    """The archive's checked ``meta.json``, which must describe an ``artifact``."""
    name = prefix + "extra/" + _META_NAME
    if name not in zf.namelist():
        raise NapasError(f"{what} {path} has no meta.json (not written by napas_gpt?)")
    meta = parse_meta(zf.read(name), f"{what} {path}")
    if meta.get("artifact") != artifact:
        raise NapasError(f"{what} {path} holds a {meta.get('artifact')!r} artifact, not {artifact}")
    return meta


def _meta(spec: PredictorSpec, artifact: str, outputs: list[str], **extra: Any) -> dict[str, Any]:
    if spec.compensation is not None:
        extra["compensation_outputs"] = COMPENSATION_OUTPUTS
    return export_meta(spec, artifact, outputs=outputs, torch_version=torch.__version__, **extra)


# ---------------------------------------------------------------------- TorchScript
def save_torchscript(spec: PredictorSpec, path: str | os.PathLike[str]) -> Path:
    """Script :class:`GPMeanPredictor` and write it (atomically) with ``meta.json``."""
    module = predictor_module(spec)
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
        meta = _read_meta(zf, prefix, path, what, "torchscript")
    try:
        with _quiet_torchscript():
            module = torch.jit.load(str(path), map_location="cpu")
    except Exception as err:
        raise NapasError(f"{what} {path} could not be loaded ({first_line(err)})") from None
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
    :meth:`GPMeanPredictor.forward_checked`; otherwise just ``y``. A spec with a
    compensation adds the program ``"compensation"``: ``ref (B, 24) -> (u_comp (B, 6),
    out_of_domain (B,))``, in the same archive (torch's own multi-program ``.pt2``
    layout; ``torch.export.load`` still returns the GP program).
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
    programs = {"model": program}
    if spec.compensation is not None:
        comp = spec.compensation
        ref = torch.tensor(np.stack([(comp.ref_low + comp.ref_high) / 2] * 2))
        with torch.no_grad():
            programs[COMPENSATION_PROGRAM] = torch.export.export(
                CompensationModule(comp).eval(), (ref,), dynamic_shapes={"ref": {0: batch}}
            )
    buf = io.BytesIO()
    package_pt2(buf, exported_programs=programs, extra_files={_META_NAME: json.dumps(meta)})
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return Path(path)


_SAFE_MEMBER = re.compile(
    r"^(archive_format|archive_version|byteorder|\.data/version|\.data/serialization_id"
    r"|models/(model|compensation)\.json|data/sample_inputs/(model|compensation)\.pt"
    r"|data/weights/((model|compensation)_weights_config\.json|weight_\d+)"
    r"|data/constants/((model|compensation)_constants_config\.json|tensor_\d+)"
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
    programs = ["model"] + (
        ["compensation"] if prefix + "models/compensation.json" in names else []
    )
    configs = [f"data/{d}/{p}_{d}_config.json" for p in programs for d in ("weights", "constants")]
    for cfg in configs:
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
    for sample in (prefix + f"data/sample_inputs/{p}.pt" for p in programs):
        if sample not in names:
            continue
        try:
            torch.load(io.BytesIO(zf.read(sample)), map_location="cpu", weights_only=True)
        except Exception as err:
            raise NapasError(
                f"{what} {path} has sample inputs that are not plain tensors ({first_line(err)})"
            ) from None


def _load_pt2(path: Path, program: str) -> tuple[Callable[..., Any] | None, dict[str, Any]]:
    """The checked archive's program ``program`` (None if absent) and its ``meta.json``."""
    what = "torch.export predictor"
    with open_checked_zip(path, what) as zf:
        prefix = _archive_prefix(zf, path, what)
        _check_pt2_archive(zf, prefix, path, what)
        meta = _read_meta(zf, prefix, path, what, "torch_export")
        present = prefix + f"models/{program}.json" in zf.namelist()
    if not present:
        return None, meta
    try:
        if program == "model":
            return torch.export.load(str(path)).module(), meta
        return load_pt2(str(path)).exported_programs[program].module(), meta
    except Exception as err:
        raise NapasError(f"{what} {path} could not be loaded ({first_line(err)})") from None


def load_torch_export(path: str | os.PathLike[str]) -> tuple[Callable[..., Any], dict[str, Any]]:
    """Load a ``.pt2`` written by :func:`save_torch_export`; return ``(callable, meta)``.

    ``callable(w)`` returns what ``meta["outputs"]`` lists: ``(y, out_of_domain)`` by
    default. The archive is checked first (CRC, members, no pickled payloads, meta.json).
    """
    module, meta = _load_pt2(Path(path), "model")
    if module is None:
        raise NapasError(f"torch.export predictor {path} has no GP program (models/model.json)")
    return module, meta


def load_torch_export_compensation(path: str | os.PathLike[str]) -> Callable[..., Any] | None:
    """The ``"compensation"`` program of a ``.pt2`` (``ref (B, 24) -> (u_comp, ood)``), or
    None for a predictor exported without compensation; checked as :func:`load_torch_export`."""
    module, _ = _load_pt2(Path(path), COMPENSATION_PROGRAM)
    return module


# ---------------------------------------------------------------------- uniform loader
@dataclass
class LoadedPredictor:
    """A predictor loaded by :func:`load_predictor`, whatever its format.

    ``predict(W)`` -> clamped ``y`` (B,) and ``predict_checked(W)`` -> ``(y, ood)`` take
    array-likes of shape (B, 8) and return numpy arrays; with an exported compensation
    (``has_compensation``), ``compensation_checked(R)`` -> ``(u_comp (B, 6), ood (B,))``
    for reference signals (B, 24).
    """

    kind: str  # "torchscript" | "torch_export" | "spec" | "c"
    path: Path
    meta: dict[str, Any]
    module: Any
    _predict: Callable[[np.ndarray], np.ndarray]
    _checked: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None
    _compensation: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None

    @property
    def has_compensation(self) -> bool:
        """Whether the artifact carries the compensation feedforward."""
        return self._compensation is not None

    def compensation_checked(self, ref: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(u_comp (B, 6), out_of_domain (B,))`` for reference signals (B, 24)."""
        if self._compensation is None:
            raise NapasError(f"predictor {self.path} was exported without a compensation")
        return self._compensation(reference_rows(ref, f"predictor {self.path}"))

    def _inputs(self, w: Any) -> np.ndarray:
        return input_rows(w, f"predictor {self.path}")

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
) -> tuple[Callable[..., Any], Callable[..., Any] | None]:
    """``fwd`` / ``checked`` (torch) as functions of a numpy batch, under ``no_grad``."""

    def predict(w: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = fwd(torch.from_numpy(w))
        return (out[0] if isinstance(out, (tuple, list)) else out).numpy()

    def predict_checked(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            y, ood = checked(torch.from_numpy(w))  # type: ignore[misc]
        return y.numpy(), ood.numpy()

    return predict, None if checked is None else predict_checked


def _torch_compensation(fn: Callable[[Tensor], Any] | None) -> Callable[..., Any] | None:
    """A torch ``ref -> (u, ood)`` as a function of a numpy batch, under ``no_grad``."""
    if fn is None:
        return None

    def compensation(ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            u, ood = fn(torch.from_numpy(ref))
        return u.numpy(), ood.numpy()

    return compensation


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
        comp = load_torch_export_compensation(path) if meta.get("has_compensation") else None
        return LoadedPredictor("torch_export", path, meta, fn, p, c, _torch_compensation(comp))
    if suffix in (".so", ".dylib", ".dll"):
        cp = CPredictor(path)
        cc = cp.compensation_checked_batch if cp.has_compensation else None
        return LoadedPredictor(
            "c", path, cp.meta, cp, cp.predict_batch, cp.predict_checked_batch, cc
        )
    open_checked_zip(path, "predictor file").close()
    if _is_spec_archive(path):
        spec = load_spec(path)
        module = predictor_module(spec)
        p, c = _torch_fns(module, module.forward_checked)
        comp = _torch_compensation(getattr(module, "compensation_checked", None))
        return LoadedPredictor("spec", path, export_meta(spec, "spec"), module, p, c, comp)
    module, meta = load_torchscript(path)
    p, c = _torch_fns(module, module.forward_checked)
    comp = _torch_compensation(
        module.compensation_checked if meta.get("has_compensation") else None
    )
    return LoadedPredictor("torchscript", path, meta, module, p, c, comp)


def _is_spec_archive(path: Path) -> bool:
    """A ``torch.save`` zip (``data.pkl``, no ``code/``) rather than a TorchScript archive."""
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError, ValueError):
        return False
    return any(n.endswith("/data.pkl") for n in names) and not any("/code/" in n for n in names)
