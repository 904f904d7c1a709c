"""Tests of napas_gpt.export.pipeline (export_all, verification, sources) and scripts/export.py.

Bad-input coverage elsewhere (not repeated here): damaged / truncated / incompatible-version
predictor files and the wrong input width of the eager / TorchScript / .pt2 / C predictors
are in ``test_export.py``; M > N inducing points in ``tests/gp/test_sparse.py``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from spec_helpers import make_spec

from napas_gpt.errors import NapasError
from napas_gpt.export import (
    find_c_compiler,
    load_predictor,
    reference_predict,
    save_spec,
    save_torchscript,
)
from napas_gpt.export.from_gp import spec_from_exact
from napas_gpt.export.pipeline import (
    MANIFEST_NAME,
    PARITY_RTOL,
    export_all,
    parity_inputs,
    resolve_source,
    spec_from_run,
    verify_artifact,
)
from napas_gpt.gp.models import DisturbanceGP
from napas_gpt.gp.train import TrainConfig, save_checkpoint, train_exact

ROOT = Path(__file__).resolve().parents[2]
CC = find_c_compiler()
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler (cc/gcc/clang) on PATH")


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One full export (all formats) of a small periodic spec, shared by the tests."""
    d = tmp_path_factory.mktemp("export")
    spec = make_spec("linear_rbf_periodic", m=50, seed=3)
    spec_path = save_spec(spec, d / "source_spec.pt")
    result = export_all(spec_path, d / "out")
    return {"spec": spec, "spec_path": spec_path, "result": result, "dir": d / "out"}


# ---------------------------------------------------------------------- export_all
def test_export_all_round_trip(exported: dict[str, Any]) -> None:
    spec, result, out = exported["spec"], exported["result"], exported["dir"]
    expected = {"spec", "torchscript", "torch_export", "c_header", "c_source", "manifest"}
    if CC is not None:
        expected.add("c_library")
    assert set(result) == expected
    names = {k: p.name for k, p in result.items()}
    assert names["torchscript"] == "predictor.pt" and names["torch_export"] == "predictor.pt2"
    assert names["c_header"] == "napas_ff.h" and names["c_source"] == "napas_ff.c"
    assert all(p.is_file() and p.parent == out for p in result.values())
    verified = set(expected) - {"manifest", "c_header"} - ({"c_source"} if CC is None else set())
    assert set(result.parity) == verified
    assert all(0 <= e <= PARITY_RTOL for e in result.parity.values()), result.parity

    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert manifest == result.manifest
    assert manifest["format"] == "napas_gpt.export_manifest" and manifest["format_version"] == 1
    assert manifest["parity"]["n_check"] == 10_000 and manifest["parity"]["rtol"] == 1e-10
    assert manifest["source"]["kind"] == "spec"
    assert manifest["spec"]["kernel"] == "linear_rbf_periodic"
    assert manifest["spec"]["n_inducing"] == 50
    for key, entry in manifest["artifacts"].items():
        path = out / entry["path"]
        assert entry["bytes"] == path.stat().st_size
        assert entry["verified"] == (key in verified)
        if entry["verified"]:
            assert entry["parity_rel_error"] == result.parity[key]

    # every artifact predicts like the oracle on fresh inputs, also for one row
    w = parity_inputs(spec, 500, seed=11)
    y_ref = reference_predict(spec, w, apply_clamp=True)
    for key in ("spec", "torchscript", "torch_export", "c_library"):
        if key not in result:
            continue
        loaded = load_predictor(result[key])
        err = np.max(np.abs(loaded.predict(w) - y_ref)) / np.max(np.abs(y_ref))
        assert err <= PARITY_RTOL, (key, err)
        assert loaded.predict(w[:1]).shape == (1,)


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
def test_exported_files_load_with_plain_torch(exported: dict[str, Any]) -> None:
    out, spec = exported["dir"], exported["spec"]
    w = torch.from_numpy(parity_inputs(spec, 8, seed=2))
    y_ref = reference_predict(spec, w.numpy(), apply_clamp=True)
    ts = torch.jit.load(str(out / "predictor.pt"))
    ex = torch.export.load(str(out / "predictor.pt2")).module()
    with torch.no_grad():
        np.testing.assert_allclose(ts(w).numpy(), y_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ex(w)[0].numpy(), y_ref, rtol=1e-12, atol=1e-12)


def test_wrong_input_width_of_exported_files(exported: dict[str, Any]) -> None:
    result = exported["result"]
    for key in ("spec", "torchscript", "c_library"):
        if key in result:
            with pytest.raises(NapasError, match=r"shape \(B, 8\), got \(3, 7\)"):
                load_predictor(result[key]).predict(np.zeros((3, 7)))


# ---------------------------------------------------------------------- verification
def test_verify_catches_wrong_artifact(exported: dict[str, Any], tmp_path: Path) -> None:
    """A valid file holding another model, and a damaged file, both fail verification."""
    spec = exported["spec"]
    other = make_spec("linear_rbf_periodic", m=50, seed=4)
    wrong = save_torchscript(other, tmp_path / "predictor.pt")
    with pytest.raises(NapasError, match=r"parity check of .*predictor\.pt failed: normwise"):
        verify_artifact(spec, wrong, n_check=200)
    damaged = tmp_path / "damaged.pt2"
    data = (exported["dir"] / "predictor.pt2").read_bytes()
    damaged.write_bytes(data[: len(data) // 2])
    with pytest.raises(NapasError) as err:
        verify_artifact(spec, damaged, n_check=200)
    assert str(damaged) in str(err.value) and "\n" not in str(err.value)


def test_verify_catches_one_weight_off_by_1e_6(exported: dict[str, Any], tmp_path: Path) -> None:
    """The check stays strict: one weight changed by 1e-6 (relative) fails it."""
    spec = exported["spec"]
    weights = spec.weights.copy()
    weights[int(np.argmax(np.abs(weights)))] *= 1.0 + 1e-6
    off = make_spec("linear_rbf_periodic", m=50, seed=3, weights=weights)
    for path in (save_spec(off, tmp_path / "spec.pt"), save_torchscript(off, tmp_path / "p.pt")):
        with pytest.raises(NapasError, match=r"parity check of .* failed: normwise"):
            verify_artifact(spec, path)


@needs_cc
def test_verify_catches_edited_c_source(exported: dict[str, Any], tmp_path: Path) -> None:
    from napas_gpt.export import compile_c_predictor

    spec = exported["spec"]
    src = (exported["dir"] / "napas_ff.c").read_text()
    head, rest = src.split("nff_weights[NFF_M] = {\n    ", 1)
    first, tail = rest.split(",", 1)
    edited = tmp_path / "napas_ff.c"
    shutil.copy(exported["dir"] / "napas_ff.h", tmp_path / "napas_ff.h")
    edited.write_text(
        head + "nff_weights[NFF_M] = {\n    " + repr(float(first) * 1.001) + "," + tail
    )
    lib = compile_c_predictor(edited, tmp_path / "libnapas_ff.so")
    with pytest.raises(NapasError, match="parity check of .*libnapas_ff.so failed"):
        verify_artifact(spec, lib, n_check=200)


def test_export_all_raises_on_failed_parity(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """An exporter that writes a wrong model: export_all refuses it and writes no manifest."""
    import napas_gpt.export.pipeline as pipeline

    spec = make_spec("rbf", m=20, seed=1)
    real = pipeline.save_torchscript
    off = make_spec("rbf", m=20, seed=1, output_mean=0.3 + 1e-6)
    monkeypatch.setattr(pipeline, "save_torchscript", lambda _spec, path: real(off, path))
    out = tmp_path / "out"
    out.mkdir()
    (out / MANIFEST_NAME).write_text("{}")  # stale manifest of an older export
    with pytest.raises(NapasError, match="parity check of .*predictor.pt failed"):
        export_all(spec, out, formats=["torchscript"])
    assert not (out / MANIFEST_NAME).exists()


@needs_cc
def test_reexport_same_dir_checks_the_new_library(tmp_path: Path) -> None:
    """The loader caches libraries by path: re-exporting in-process must check the new one."""
    first = export_all(make_spec("rbf", m=12, seed=1), tmp_path, formats=["c"])
    second = export_all(make_spec("rbf", m=12, seed=2), tmp_path, formats=["c"])
    assert first["c_library"] == second["c_library"]
    assert second.parity["c_library"] <= PARITY_RTOL


def test_export_all_formats_and_no_compile(tmp_path: Path) -> None:
    spec = make_spec("linear_rbf", m=20)
    result = export_all(spec, tmp_path, formats=("c", "torchscript"), compile_c=False)
    assert set(result) == {"spec", "torchscript", "c_header", "c_source", "manifest"}
    assert "c_source" in result.unverified and "c_source" not in result.parity
    entry = result.manifest["artifacts"]["c_source"]
    assert entry["verified"] is False and "compile_c=False" in entry["reason"]
    for bad, match in (([], "formats is empty"), (["onnx"], "unknown export format")):
        with pytest.raises(NapasError, match=match):
            export_all(spec, tmp_path, formats=bad)
    with pytest.raises(NapasError, match="twice"):
        export_all(spec, tmp_path, formats=["c", "c"])
    with pytest.raises(NapasError, match="source_kind"):
        export_all(spec, tmp_path, source_kind="file")
    with pytest.raises(NapasError, match="training run dir .* does not exist"):
        export_all(tmp_path / "no_run", tmp_path, source_kind="run")


# ---------------------------------------------------------------------- bad sources
def test_untrained_spec_refused(tmp_path: Path) -> None:
    ln2 = math.log(2.0)
    spec = make_spec("linear_rbf_periodic", m=10, outputscale=ln2, rbf_lengthscale=[ln2] * 8)
    spec.period = ln2
    with pytest.raises(NapasError, match="never trained"):
        export_all(spec, tmp_path)
    path = save_spec(spec, tmp_path / "untrained.pt")
    with pytest.raises(NapasError, match=f"{path}.*gpytorch defaults"):
        resolve_source(spec=path)


def test_resolve_source_arguments(tmp_path: Path) -> None:
    with pytest.raises(NapasError, match="exactly one of spec"):
        resolve_source()
    with pytest.raises(NapasError, match="got both"):
        resolve_source(spec="a.pt", run="b")
    with pytest.raises(NapasError, match="does not exist"):
        resolve_source(spec=tmp_path / "missing.pt")
    with pytest.raises(NapasError, match="is a folder"):
        resolve_source(spec=tmp_path)
    with pytest.raises(NapasError, match="does not exist"):
        resolve_source(run=tmp_path / "nope")


@pytest.fixture(scope="module")
def exact_model() -> DisturbanceGP:
    rng = np.random.default_rng(0)
    n = 80
    w = np.column_stack([rng.uniform(0.01, 0.1, (n, 2)), 1e-5 * rng.standard_normal((n, 6))])
    y = 3.0 * np.sin(2 * np.pi * w[:, 0] / 0.027) + 0.1 * rng.standard_normal(n)
    model = DisturbanceGP(w, y, "linear_rbf_periodic")
    model.initialize_from_physics(pitch=0.027)
    train_exact(model, TrainConfig(max_iter=5, min_iter=5, warm_start_points=0, progress=False))
    model.eval()
    return model


def _run_dir(
    d: Path, model: DisturbanceGP, *, extra: Any = "default", metrics: bool = True
) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    if extra == "default":
        extra = {"config": {"model": {"name": "exact"}}, "dataset_sha256": "cd" * 32}
    save_checkpoint(model, d / "model.pt", extra=extra)
    if metrics:
        (d / "metrics.json").write_text(json.dumps({"bfr_val": 91.5, "nll": float("nan")}))
    return d


def test_spec_from_exact_is_the_exact_posterior_mean(exact_model: DisturbanceGP) -> None:
    spec = spec_from_exact(exact_model)
    assert spec.n_inducing == exact_model.train_z.shape[0] and spec.metadata["model"] == "exact"
    train_w = (exact_model.train_z * exact_model.input_scale + exact_model.input_mean).numpy()
    # The box: training min / max widened by a quarter of each physical lengthscale.
    lengthscale = np.asarray(exact_model.hyperparameters()["rbf_lengthscale_physical"])
    np.testing.assert_allclose(spec.domain_low, train_w.min(0) - 0.25 * lengthscale, rtol=1e-12)
    np.testing.assert_allclose(spec.domain_high, train_w.max(0) + 0.25 * lengthscale, rtol=1e-12)
    assert spec.clamp == pytest.approx(
        5.0 * np.abs(exact_model.train_targets.numpy() + float(exact_model.output_mean)).max()
    )
    w = parity_inputs(spec, 300, seed=5)
    y_gp = exact_model.predict_mean(w)
    y_spec = reference_predict(spec, w)
    assert np.max(np.abs(y_spec - y_gp)) <= 1e-9 * np.max(np.abs(y_gp))


def test_export_from_exact_run_dir(exact_model: DisturbanceGP, tmp_path: Path) -> None:
    run = _run_dir(tmp_path / "run", exact_model)
    spec = spec_from_run(run)
    assert spec.metadata["dataset_sha256"] == "cd" * 32 and spec.metadata["bfr_val"] == 91.5
    result = export_all(run, tmp_path / "out", formats=["torchscript"])
    assert result.manifest["source"] == {"kind": "run", "path": str(run)}
    assert result.manifest["spec"]["model"] == "exact"
    assert result.parity["torchscript"] <= PARITY_RTOL


def test_bad_run_dirs_refused(exact_model: DisturbanceGP, tmp_path: Path) -> None:
    no_metrics = _run_dir(tmp_path / "unfinished", exact_model, metrics=False)
    with pytest.raises(NapasError, match="no metrics.json: the training did not finish"):
        spec_from_run(no_metrics)
    no_meta = _run_dir(tmp_path / "nometa", exact_model, extra=None)
    with pytest.raises(NapasError, match="no training metadata"):
        spec_from_run(no_meta)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "metrics.json").write_text("{}")
    with pytest.raises(NapasError, match="neither predictor_spec.pt"):
        spec_from_run(empty)

    w = (exact_model.train_z * exact_model.input_scale + exact_model.input_mean).numpy()
    y = (exact_model.train_targets + exact_model.output_mean).numpy()
    untrained = DisturbanceGP(w, y, "linear_rbf_periodic")
    with pytest.raises(NapasError, match="never trained"):
        spec_from_run(_run_dir(tmp_path / "untrained", untrained))
    with pytest.raises(NapasError, match="never trained"):
        spec_from_exact(untrained)

    nan_model = DisturbanceGP(w, y, "linear_rbf_periodic")
    nan_model.load_state_dict(exact_model.state_dict())
    with torch.no_grad():
        nan_model.rbf.raw_lengthscale[0, 3] = float("nan")
    with pytest.raises(NapasError, match="raw_lengthscale is not finite"):
        spec_from_run(_run_dir(tmp_path / "nan", nan_model))


# ---------------------------------------------------------------------- the script
def _script(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "export.py"), *args, f"hydra.run.dir={cwd}/hy"],
        capture_output=True,
        text=True,
        cwd=cwd,
        env=env,
        timeout=600,
    )


def test_script_bad_spec_path_exits_2(tmp_path: Path) -> None:
    proc = _script(f"spec={tmp_path}/missing_spec.pt", cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "does not exist" in lines[0]


def test_script_exports_a_spec(exported: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "deploy"
    # c_flags written as conf/export.yaml documents it (a flag with '=' must be quoted)
    proc = _script(
        f"spec={exported['spec_path']}",
        f"out={out}",
        "formats=[torchscript,c]",
        'c_flags=["-O2","-ffp-contract=fast"]',
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    manifest = json.loads((out / MANIFEST_NAME).read_text())
    assert manifest["formats"] == ["torchscript", "c"]
    assert manifest["c_flags"] == ["-O2", "-ffp-contract=fast"]
    assert manifest["source"] == {
        "kind": "spec",
        "path": str(exported["spec_path"]),
        "sha256": exported["result"].manifest["source"]["sha256"],
    }
    assert manifest["artifacts"]["torchscript"]["verified"] is True
    assert "parity" in proc.stdout
