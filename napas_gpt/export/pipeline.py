"""Export pipeline: a predictor spec (or a training run) -> every deployable artifact, verified.

:func:`export_all` writes into one folder::

    predictor_spec.pt      the PredictorSpec itself (source of truth, ``load_spec``)
    predictor.pt           TorchScript          (format "torchscript")
    predictor.pt2          torch.export program (format "torch_export")
    napas_ff.h, napas_ff.c C99 sources          (format "c")
    libnapas_ff.so         the C sources compiled here (when a C compiler exists)
    export_manifest.json   paths, sha256, sizes and the parity numbers below

Every artifact is read back from disk with its own loader and must match the literal
numpy oracle :func:`~napas_gpt.export.oracle.reference_predict` (clamped) on ``n_check``
(10k) random inputs drawn uniformly from the spec's training-domain box:
``max |y - y_ref| <= rtol * max |y_ref|`` with ``rtol = 1e-10`` (the normwise criterion of
``tests/export``), for the batch call, the out-of-domain call and a few single-row calls.
A failure raises :class:`~napas_gpt.errors.NapasError` naming the file and the error, and
no manifest is written. The C sources can only be checked through a compiled library; if
none was built (``compile_c=False`` or no compiler) the manifest marks them unverified.

A spec with a compensation (:mod:`napas_gpt.export.compensation`) is checked the same
way in every artifact: ``compensation_checked`` on ``n_check`` reference rows drawn
uniformly from the reference box widened by :data:`COMPENSATION_WIDEN` on each side (so
both in- and out-of-domain rows occur), plus 4 single rows, against the literal torch
evaluator :func:`~napas_gpt.export.compensation.reference_compensation`: the same normwise
bound on the wrench, and every out-of-domain flag equal. An artifact that has a
compensation the spec lacks (or the reverse) fails.

Sources (:func:`resolve_source`): a spec file, a :class:`PredictorSpec`, or a training run
dir (``scripts/train.py``): its ``predictor_spec.pt`` (``model=sr`` / ``model=sgpr``), else
its exact ``model.pt``, turned into a spec by
:func:`~napas_gpt.export.from_gp.spec_from_exact` (inducing points =
all N training points, weights ``alpha = (K + s^2 I)^-1 (y - mean)``). Untrained models
(hyperparameters still at the gpytorch defaults, a run without ``metrics.json``, a
checkpoint without training metadata) and non-finite hyperparameters are refused.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from napas_gpt import __version__
from napas_gpt.data.statistics import CLAMP_FACTOR
from napas_gpt.errors import NapasError, positive_number, whole_number
from napas_gpt.export.c_export import compile_c_predictor, find_c_compiler, write_c_predictor
from napas_gpt.export.compensation import CompensationSpec, reference_compensation
from napas_gpt.export.from_gp import check_spec_trained, spec_from_exact
from napas_gpt.export.oracle import reference_out_of_domain, reference_predict
from napas_gpt.export.spec import PredictorSpec, load_spec, save_spec
from napas_gpt.export.torch_export import (
    LoadedPredictor,
    load_predictor,
    save_torch_export,
    save_torchscript,
)
from napas_gpt.gp.train import load_checkpoint
from napas_gpt.io import atomic_write_json, first_line, json_safe, now_utc

__all__ = [
    "FORMATS",
    "MANIFEST_NAME",
    "PARITY_RTOL",
    "ExportResult",
    "export_all",
    "parity_inputs",
    "resolve_source",
    "spec_from_run",
    "verify_artifact",
]

FORMATS: tuple[str, ...] = ("torchscript", "torch_export", "c")
"""Export formats :func:`export_all` knows, in the order it writes them."""

PARITY_RTOL = 1e-10
"""Normwise relative parity bound against :func:`reference_predict`."""
COMPENSATION_WIDEN = 0.25
"""Compensation parity rows: the reference box widened by this fraction of its width."""

N_CHECK = 10_000
MANIFEST_NAME = "export_manifest.json"
MANIFEST_FORMAT = "napas_gpt.export_manifest"
MANIFEST_VERSION = 1
SPEC_NAME = "predictor_spec.pt"
FILE_NAMES: dict[str, str] = {
    "spec": SPEC_NAME,
    "torchscript": "predictor.pt",
    "torch_export": "predictor.pt2",
    "c_header": "napas_ff.h",
    "c_source": "napas_ff.c",
    "c_library": "libnapas_ff.so",
    "manifest": MANIFEST_NAME,
}
"""Artifact key -> file name inside the export folder."""


class ExportResult(dict[str, Path]):
    """What :func:`export_all` wrote: artifact key -> absolute path (a plain ``dict``).

    Keys: ``spec``, ``torchscript``, ``torch_export``, ``c_header``, ``c_source``,
    ``c_library`` (those written) and ``manifest``. Extra attributes:

    * ``parity``: key -> normwise relative error against the oracle (verified artifacts);
    * ``unverified``: key -> reason, for written files that could not be checked;
    * ``manifest``: the manifest contents (also in ``export_manifest.json``).
    """

    def __init__(self) -> None:
        super().__init__()
        self.parity: dict[str, float] = {}
        self.unverified: dict[str, str] = {}
        self.manifest: dict[str, Any] = {}


# ---------------------------------------------------------------------- sources
def spec_from_run(
    run_dir: str | os.PathLike[str], *, clamp_factor: float = CLAMP_FACTOR
) -> PredictorSpec:
    """The spec of a finished ``scripts/train.py`` run dir (module docstring): it needs
    ``metrics.json``, written last (without it the training did not finish)."""
    run = Path(run_dir)
    if not run.is_dir():
        raise NapasError(f"training run dir {run} does not exist (or is not a folder)")
    metrics_path = run / "metrics.json"
    if not metrics_path.is_file():
        raise NapasError(
            f"training run dir {run} has no metrics.json: the training did not finish"
            " (or this is not a scripts/train.py run dir)"
        )
    try:
        metrics = json.loads(metrics_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise NapasError(f"{metrics_path} is not readable JSON ({err})") from None
    if not isinstance(metrics, dict):
        raise NapasError(f"{metrics_path} is not a JSON object")
    spec_path = run / SPEC_NAME
    if spec_path.is_file():
        spec = load_spec(spec_path)
        check_spec_trained(spec, str(spec_path))
        return spec
    model_path = run / "model.pt"
    if not model_path.is_file():
        raise NapasError(
            f"training run dir {run} has neither {SPEC_NAME} (sparse runs) nor model.pt (exact runs)"
        )
    try:
        model, extra = load_checkpoint(model_path)
    except NapasError:
        raise
    except Exception as err:  # state dict of another kernel / shape: torch's long message
        raise NapasError(f"{model_path}: not a loadable exact model ({first_line(err)})") from None
    if not isinstance(extra, dict) or "dataset_sha256" not in extra or "config" not in extra:
        raise NapasError(
            f"{model_path}: checkpoint has no training metadata (config, dataset_sha256):"
            " not written by a training run"
        )
    metadata = {
        "dataset_sha256": str(extra["dataset_sha256"]),
        "source_run": str(run),
        **{k: metrics[k] for k in ("bfr_val", "nll", "iterations", "converged") if k in metrics},
    }
    return spec_from_exact(
        model, clamp_factor=clamp_factor, metadata=metadata, source=str(model_path)
    )


def resolve_source(
    spec: str | os.PathLike[str] | PredictorSpec | None = None,
    run: str | os.PathLike[str] | None = None,
    *,
    clamp_factor: float = CLAMP_FACTOR,
) -> PredictorSpec:
    """Exactly one of ``spec`` (a :class:`PredictorSpec` or a ``predictor_spec.pt`` path)
    or ``run`` (a training run dir, see :func:`spec_from_run`) -> a checked spec."""
    if (spec is None) == (run is None):
        raise NapasError(
            "give exactly one of spec=<predictor_spec.pt> or run=<training run dir>"
            + (" (got both)" if spec is not None else "")
        )
    if run is not None:
        return spec_from_run(run, clamp_factor=clamp_factor)
    if isinstance(spec, PredictorSpec):
        spec.validate()
        check_spec_trained(spec)
        return spec
    path = Path(str(spec))
    if path.is_dir():
        raise NapasError(f"spec={path} is a folder; pass run={path} for a training run dir")
    loaded = load_spec(path)
    check_spec_trained(loaded, str(path))
    return loaded


# ---------------------------------------------------------------------- parity
def parity_inputs(spec: PredictorSpec, n: int = N_CHECK, *, seed: int = 0) -> np.ndarray:
    """``n`` inputs (n, 8) drawn uniformly from the spec's domain box (seeded)."""
    if n < 1:
        raise NapasError(f"parity check needs n >= 1 inputs, got {n}")
    rng = np.random.default_rng(seed)
    u = rng.random((int(n), spec.domain_low.shape[0]))
    return spec.domain_low + u * (spec.domain_high - spec.domain_low)


def compensation_parity_inputs(comp: CompensationSpec, n: int, *, seed: int = 0) -> np.ndarray:
    """``n`` reference rows (n, 24) uniform in the widened reference box (seeded)."""
    rng = np.random.default_rng([int(seed), 24])
    width = comp.ref_high - comp.ref_low
    low = comp.ref_low - COMPENSATION_WIDEN * width
    return low + rng.random((int(n), comp.ref_low.shape[0])) * (1 + 2 * COMPENSATION_WIDEN) * width


def _verify_compensation(
    spec: PredictorSpec, loaded: LoadedPredictor, path: Path, n: int, rtol: float, seed: int
) -> dict[str, Any]:
    """The compensation part of :func:`verify_artifact` (module docstring); {} without one."""
    comp = spec.compensation
    if comp is None:
        if loaded.has_compensation:
            raise NapasError(f"parity check of {path} failed: it has a compensation the spec lacks")
        return {}
    if not loaded.has_compensation:
        raise NapasError(f"parity check of {path} failed: the spec's compensation is missing")
    ref = compensation_parity_inputs(comp, n, seed=seed)
    u_ref, ood_ref = (x.numpy() for x in reference_compensation(comp, ref))
    try:
        u, ood = loaded.compensation_checked(ref)
        singles = np.concatenate([loaded.compensation_checked(ref[i : i + 1])[0] for i in range(4)])
    except NapasError:
        raise
    except Exception as err:
        raise NapasError(
            f"parity check of {path} failed: its compensation raised {first_line(err)}"
        ) from None
    scale = float(np.max(np.abs(u_ref))) or 1.0
    err = max(_rel_error(u, u_ref, scale), _rel_error(singles, u_ref[:4], scale))
    if not err <= rtol:
        raise NapasError(
            f"parity check of {path} failed: compensation normwise relative error {err:.3e}"
            f" > {rtol:g} (max |u_ref| = {scale:.6g})"
        )
    mismatches = int(np.sum(np.asarray(ood, dtype=bool) != ood_ref))
    if mismatches:
        raise NapasError(
            f"parity check of {path} failed: {mismatches} of {n} compensation out-of-domain"
            " flags differ from the reference evaluator"
        )
    return {
        "compensation_parity_rel_error": err,
        "compensation_ood_fraction": float(np.mean(ood_ref)),
    }


def _rel_error(y: np.ndarray, y_ref: np.ndarray, scale: float) -> float:
    y = np.asarray(y, dtype=np.float64)
    if y.shape != y_ref.shape:
        return math.inf
    err = float(np.max(np.abs(y - y_ref))) / scale
    return err if math.isfinite(err) else math.inf


def verify_artifact(
    spec: PredictorSpec,
    path: str | os.PathLike[str],
    *,
    w: np.ndarray | None = None,
    n_check: int = N_CHECK,
    rtol: float = PARITY_RTOL,
    seed: int = 0,
) -> dict[str, Any]:
    """Load ``path`` (``.pt`` / ``.pt2`` / ``.so`` / spec) and check it against ``spec``.

    Compares the batch prediction, the checked call's ``y`` and 4 single-row calls with
    the clamped oracle on ``w`` (default: :func:`parity_inputs`). Returns
    ``{"parity_rel_error", "ood_mismatches", "n_check"}``; raises NapasError naming the
    file if the error exceeds ``rtol`` (or, for a spec without a variance matrix, if any
    out-of-domain flag differs from the oracle's). With a compensation (module docstring)
    it adds ``compensation_parity_rel_error`` and ``compensation_ood_fraction``.
    """
    path = Path(path)
    if w is None:
        w = parity_inputs(spec, n_check, seed=seed)
    y_ref = reference_predict(spec, w, apply_clamp=True)
    scale = float(np.max(np.abs(y_ref)))
    scale = scale if scale > 0 else 1.0
    if path.suffix.lower() in (".so", ".dylib", ".dll") and path.is_file():
        # The dynamic loader reuses a library already loaded under the same path, even if
        # the file was replaced since: load a private copy so the bytes on disk are checked.
        tmp = Path(tempfile.mkdtemp(prefix="napas_verify_"))
        copy = tmp / f"{path.stem}_{os.getpid()}_{id(w)}{path.suffix}"
        shutil.copyfile(path, copy)
        try:
            loaded = load_predictor(copy)
        except NapasError as err:
            raise NapasError(str(err).replace(str(copy), str(path))) from None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)  # a loaded library stays mapped
    else:
        loaded = load_predictor(path)
    try:
        y = loaded.predict(w)
        y_chk, ood = loaded.predict_checked(w)
        singles = np.concatenate([loaded.predict(w[i : i + 1]) for i in range(min(4, len(w)))])
    except NapasError:
        raise
    except Exception as err:  # a predictor that loads but fails to run
        raise NapasError(
            f"parity check of {path} failed: the predictor raised {first_line(err)}"
        ) from None
    err = max(
        _rel_error(y, y_ref, scale),
        _rel_error(y_chk, y_ref, scale),
        _rel_error(singles, y_ref[: len(singles)], scale),
    )
    if not err <= rtol:
        raise NapasError(
            f"parity check of {path} failed: normwise relative error {err:.3e} > {rtol:g}"
            f" on {len(w)} in-domain inputs (max |y_ref| = {scale:.6g} N)"
        )
    ood_ref = reference_out_of_domain(spec, w)
    mismatches = int(np.sum(np.asarray(ood, dtype=bool) != ood_ref))
    if mismatches and not spec.has_variance:
        raise NapasError(
            f"parity check of {path} failed: {mismatches} of {len(w)} out-of-domain flags"
            " differ from the oracle"
        )
    comp = _verify_compensation(spec, loaded, path, max(len(w), 4), rtol, seed)
    return {"parity_rel_error": err, "ood_mismatches": mismatches, "n_check": int(len(w)), **comp}


# ---------------------------------------------------------------------- export
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _check_formats(formats: Sequence[str]) -> tuple[str, ...]:
    if isinstance(formats, str):
        formats = [formats]
    fmts = tuple(str(f) for f in formats)
    if not fmts:
        raise NapasError(f"formats is empty; choose from {list(FORMATS)}")
    bad = [f for f in fmts if f not in FORMATS]
    if bad:
        raise NapasError(f"unknown export format(s) {bad}; valid: {list(FORMATS)}")
    if len(set(fmts)) != len(fmts):
        raise NapasError(f"formats lists a format twice: {list(fmts)}")
    return tuple(f for f in FORMATS if f in fmts)


def _source(
    spec_or_path: PredictorSpec | str | os.PathLike[str], source_kind: str, clamp_factor: float
) -> tuple[PredictorSpec, dict[str, Any]]:
    """The spec to export and the manifest's record of where it came from."""
    source: dict[str, Any]
    if isinstance(spec_or_path, PredictorSpec):
        spec, source = resolve_source(spec=spec_or_path), {"kind": "object"}
    else:
        src = Path(spec_or_path)
        kind = source_kind if source_kind != "auto" else ("run" if src.is_dir() else "spec")
        if kind == "run":
            spec = resolve_source(run=src, clamp_factor=clamp_factor)
            source = {"kind": "run", "path": str(src)}
        else:
            spec = resolve_source(spec=src)
            source = {"kind": "spec", "path": str(src), "sha256": _sha256(src)}
    return spec, source


def _write_artifacts(
    spec: PredictorSpec, out: Path, fmts: Sequence[str], compile_c: bool, c_flags: Sequence[str]
) -> ExportResult:
    """Write the spec and each format of ``fmts`` into ``out`` (the C library only where a
    compiler exists and ``compile_c``); what is not verified says why."""
    result = ExportResult()
    result["spec"] = save_spec(spec, out / SPEC_NAME)
    if "torchscript" in fmts:
        result["torchscript"] = save_torchscript(spec, out / FILE_NAMES["torchscript"])
    if "torch_export" in fmts:
        result["torch_export"] = save_torch_export(spec, out / FILE_NAMES["torch_export"])
    if "c" in fmts:
        h_path, c_path = write_c_predictor(spec, out)
        result["c_header"], result["c_source"] = h_path, c_path
        if not compile_c:
            result.unverified["c_source"] = "not compiled (compile_c=False)"
        elif find_c_compiler() is None:
            result.unverified["c_source"] = "no C compiler found (set $CC or install cc/gcc)"
            warnings.warn(
                f"no C compiler: {c_path} was written but not compiled or checked",
                UserWarning,
                stacklevel=3,
            )
        else:
            lib = compile_c_predictor(c_path, out / FILE_NAMES["c_library"], extra_flags=c_flags)
            result["c_library"] = lib

    return result


def _manifest(
    spec: PredictorSpec,
    source: dict[str, Any],
    result: ExportResult,
    checks: dict[str, dict[str, Any]],
    fmts: Sequence[str],
    c_flags: Sequence[str],
    parity: tuple[int, int, float],
) -> dict[str, Any]:
    """The export manifest: the source, the spec's summary, each artifact's size, hash and
    parity check (``parity``: the number of check inputs, their seed, the bound)."""
    artifacts: dict[str, Any] = {}
    for key, path in result.items():
        entry: dict[str, Any] = {
            "path": path.name,
            "bytes": path.stat().st_size,
            "sha256": _sha256(path),
            "verified": key in checks,
        }
        if key in checks:
            entry.update(checks[key])
        if key in result.unverified:
            entry["reason"] = result.unverified[key]
        artifacts[key] = entry
    n_check, seed, rtol = parity
    return {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "created": now_utc(),
        "package_version": __version__,
        "torch_version": torch.__version__,
        "source": source,
        "spec": {
            "kernel": spec.kernel,
            "n_inducing": spec.n_inducing,
            "model": spec.metadata.get("model", "unknown"),
            "dataset_sha256": spec.metadata.get("dataset_sha256", "unknown"),
            "clamp": spec.clamp,
            "has_variance": spec.has_variance,
            "has_compensation": spec.has_compensation,
            "compensation_terms": (
                [t.label() for t in spec.compensation.terms] if spec.compensation else []
            ),
            "not_compensable": spec.compensation.not_compensable if spec.compensation else [],
        },
        "formats": list(fmts),
        "c_flags": list(c_flags),
        "parity": {
            "criterion": "max|y - y_ref| <= rtol * max|y_ref|, y_ref = reference_predict (clamped)",
            "inputs": "uniform in [domain_low, domain_high]",
            "n_check": int(n_check),
            "seed": int(seed),
            "rtol": float(rtol),
        },
        "artifacts": artifacts,
    }


def export_all(
    spec_or_path: PredictorSpec | str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    formats: Sequence[str] = FORMATS,
    compile_c: bool = True,
    c_flags: Sequence[str] = (),
    n_check: int = N_CHECK,
    rtol: float = PARITY_RTOL,
    seed: int = 0,
    source_kind: str = "auto",
    clamp_factor: float = CLAMP_FACTOR,
) -> ExportResult:
    """Write every requested artifact into ``out_dir`` and verify each against the oracle.

    ``spec_or_path``: a :class:`PredictorSpec`, a ``predictor_spec.pt`` or a training run
    dir (:func:`resolve_source`; ``source_kind`` ``"spec"`` / ``"run"`` says which a path
    is, ``"auto"``: a folder is a run dir). A stale ``export_manifest.json`` in ``out_dir``
    is removed first, so a manifest only ever describes a fully verified export.
    ``formats``: subset of :data:`FORMATS`; ``compile_c``: build and verify
    ``libnapas_ff.so`` when a C compiler exists, with extra ``c_flags`` (e.g.
    ``["-march=native", "-ffp-contract=fast"]``); ``n_check``, ``rtol``, ``seed``: the
    parity check (module docstring); ``clamp_factor``: output bound of a spec built from an
    exact model. Returns an :class:`ExportResult`.

    Raises:
        NapasError: bad source, bad format list, untrained model, a compiler error, or
            an artifact that fails its parity check.
    """
    fmts = _check_formats(formats)
    seed = whole_number(seed, "check.seed", "export check")
    rtol = positive_number(rtol, "check.rtol", "export check")
    if source_kind not in ("auto", "spec", "run"):
        raise NapasError(f"source_kind must be 'auto', 'spec' or 'run', got {source_kind!r}")
    spec, source = _source(spec_or_path, source_kind, clamp_factor)
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise NapasError(
            f"{out}: the export folder is a file (or under one), not a folder"
        ) from None
    manifest_path = out / MANIFEST_NAME
    if manifest_path.exists():
        manifest_path.unlink()

    result = _write_artifacts(spec, out, fmts, compile_c, c_flags)
    w = parity_inputs(spec, n_check, seed=seed)
    checks: dict[str, dict[str, Any]] = {}
    for key in ("spec", "torchscript", "torch_export", "c_library"):
        if key in result:
            checks[key] = verify_artifact(spec, result[key], w=w, rtol=rtol)
            result.parity[key] = checks[key]["parity_rel_error"]
    if "c_library" in result:  # the library is the compiled source: same numbers
        result.parity["c_source"] = result.parity["c_library"]
        checks["c_source"] = {**checks["c_library"], "verified_via": FILE_NAMES["c_library"]}

    manifest = _manifest(spec, source, result, checks, fmts, c_flags, (len(w), seed, rtol))
    manifest = json_safe(manifest)
    result["manifest"] = atomic_write_json(manifest_path, manifest)
    result.manifest = manifest
    return result
