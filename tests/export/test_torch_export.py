"""Tests of napas_gpt.export.torch_export: the eager module, TorchScript and torch.export
artifacts, their out-of-domain flags and clamp, damaged files, the uniform loader and the
meta.json they carry. Parity criterion: see ``spec_helpers.py``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from spec_helpers import (
    CC,
    MEAN,
    SCALE,
    _check_ood,
    assert_parity,
    in_domain_inputs,
    make_spec,
)

from napas_gpt.errors import NapasError
from napas_gpt.export import (
    CPredictor,
    GPMeanPredictor,
    compile_c_predictor,
    load_predictor,
    load_spec,
    load_torch_export,
    load_torchscript,
    reference_predict,
    save_torch_export,
    save_torchscript,
    write_c_predictor,
)


# ---------------------------------------------------------------------- parity
def test_parity_eager(case: dict[str, Any]) -> None:
    module = GPMeanPredictor(case["spec"])
    assert not list(module.parameters())
    assert all(b.dtype == torch.float64 for b in module.buffers())
    with torch.no_grad():
        y = module(torch.from_numpy(case["w"]))
        y1 = module(torch.from_numpy(case["w"][:1]))
        y32 = module(torch.from_numpy(case["w"][:100]).float())
    assert_parity(y.numpy(), case["y_ref"])
    assert_parity(y1.numpy(), case["y_ref"][:1])
    assert y32.dtype == torch.float64 and y32.shape == (100,)


def test_parity_torchscript(case: dict[str, Any]) -> None:
    path = case["dir"] / "predictor.pt"
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        save_torchscript(case["spec"], path)
        module, meta = load_torchscript(path)
    assert not [r for r in rec if "deprecated" in str(r.message)], [str(r.message) for r in rec]
    assert meta["kernel"] == case["kernel"] and meta["format_version"] == 1
    with torch.no_grad():
        assert_parity(module(torch.from_numpy(case["w"])).numpy(), case["y_ref"])
        assert_parity(module(torch.from_numpy(case["w"][:1])).numpy(), case["y_ref"][:1])
        y, ood = module.forward_checked(torch.from_numpy(case["w"]))
    assert_parity(y.numpy(), case["y_ref"])
    assert not ood.any()


def test_parity_torch_export(case: dict[str, Any]) -> None:
    path = case["dir"] / "predictor.pt2"
    save_torch_export(case["spec"], path)
    fn, meta = load_torch_export(path)
    assert meta["outputs"] == ["y", "out_of_domain"]
    with torch.no_grad():
        y, ood = fn(torch.from_numpy(case["w"]))
        y1, _ = fn(torch.from_numpy(case["w"][:1]))
    assert_parity(y.numpy(), case["y_ref"])
    assert_parity(y1.numpy(), case["y_ref"][:1])
    assert ood.dtype == torch.bool and not ood.any()


def test_parity_at_domain_corners(tmp_path: Path) -> None:
    """Worst case for the expanded-square cancellation: short lengthscales, box corners."""
    rng = np.random.default_rng(6)
    z = rng.choice([-3.0, 3.0], (500, 8)) * rng.uniform(0.9, 1.0, (500, 8))
    inducing = z[:200] + 0.1 * rng.standard_normal((200, 8))  # |u|^2 ~ 1800 near a point
    spec = make_spec(
        "linear_rbf_periodic",
        seed=5,
        rbf_lengthscale=np.full(8, 0.2),
        inducing=inducing,
        linear_variance=[0.0, 0.0],  # let the stationary (cancelling) part dominate
        output_mean=0.0,
    )
    w = MEAN + z * SCALE
    y_ref = reference_predict(spec, w)
    assert np.max(np.abs(y_ref)) > 1.0  # the stationary part is not negligible here
    with torch.no_grad():
        assert_parity(GPMeanPredictor(spec)(torch.from_numpy(w)).numpy(), y_ref)
    if CC is not None:
        _, c_path = write_c_predictor(spec, tmp_path)
        cp = CPredictor(compile_c_predictor(c_path, tmp_path / "corners.so"))
        assert_parity(cp.predict_batch(w), y_ref)


# ---------------------------------------------------------------------- out of domain, clamp
def test_ood_and_clamp_eager_and_torchscript(ood_case: dict[str, Any]) -> None:
    module = GPMeanPredictor(ood_case["spec"])
    save_torchscript(ood_case["spec"], ood_case["dir"] / "p.pt")
    scripted, _ = load_torchscript(ood_case["dir"] / "p.pt")
    w = torch.from_numpy(ood_case["w"])
    for m in (module, scripted):
        with torch.no_grad():
            y, ood = m.forward_checked(w)
            _check_ood(y, ood, ood_case)
            np.testing.assert_array_equal(m(w).numpy(), y.numpy())
            std = m.predictive_std(w[torch.from_numpy(ood_case["finite"])]).numpy()
        np.testing.assert_allclose(std, ood_case["std"], rtol=1e-8, atol=1e-14)


def test_ood_and_clamp_torch_export(ood_case: dict[str, Any]) -> None:
    save_torch_export(ood_case["spec"], ood_case["dir"] / "p.pt2")
    fn, _ = load_torch_export(ood_case["dir"] / "p.pt2")
    y, ood = fn(torch.from_numpy(ood_case["w"]))
    _check_ood(y, ood, ood_case)
    save_torch_export(ood_case["spec"], ood_case["dir"] / "plain.pt2", checked=False)
    fn2, meta = load_torch_export(ood_case["dir"] / "plain.pt2")
    assert meta["outputs"] == ["y"]
    np.testing.assert_array_equal(fn2(torch.from_numpy(ood_case["w"])).numpy(), y.numpy())


# ---------------------------------------------------------------------- bad inputs
def test_wrong_input_width(tmp_path: Path) -> None:
    spec = make_spec("rbf", m=10)
    bad = torch.zeros(3, 7, dtype=torch.float64)
    msg = r"predictor expects inputs of shape \(B, 8\), got \[3, 7\]"
    with pytest.raises(RuntimeError, match=msg):
        GPMeanPredictor(spec)(bad)
    save_torchscript(spec, tmp_path / "p.pt")
    scripted, _ = load_torchscript(tmp_path / "p.pt")
    with pytest.raises((RuntimeError, torch.jit.Error), match=msg):  # jit.Error: not a subclass
        scripted(bad)
    save_torch_export(spec, tmp_path / "p.pt2")
    fn, _ = load_torch_export(tmp_path / "p.pt2")
    with pytest.raises(Exception, match=r"w.size\(\)\[1\] == 8"):
        fn(bad)
    loaded = load_predictor(tmp_path / "p.pt2")
    with pytest.raises(NapasError, match=r"expects inputs of shape \(B, 8\), got \(3, 7\)"):
        loaded.predict(bad.numpy())


def _damaged(src: Path, dst: Path, how: str) -> Path:
    data = bytearray(src.read_bytes())
    if how == "truncated":
        data = data[: len(data) // 2]
    elif how == "garbage":
        data = bytearray(np.random.default_rng(0).integers(0, 256, len(data), dtype=np.uint8))
    elif how == "flipped":  # corrupt bytes inside the largest stored member
        with zipfile.ZipFile(src) as zf:
            info = max(zf.infolist(), key=lambda i: i.file_size)
        off = info.header_offset  # local header: its extra field (alignment padding) differs
        n_name = int.from_bytes(data[off + 26 : off + 28], "little")
        n_extra = int.from_bytes(data[off + 28 : off + 30], "little")
        start = off + 30 + n_name + n_extra
        for i in range(start + 8, start + 40):
            data[i] ^= 0xFF
    elif how == "empty":
        data = bytearray()
    dst.write_bytes(bytes(data))
    return dst


def _rewrite_meta(src: Path, dst: Path, **changes: Any) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename.endswith("extra/meta.json"):
                meta = json.loads(data)
                meta.update(changes)
                data = json.dumps(meta).encode()
            zout.writestr(info, data)
    return dst


@pytest.mark.parametrize("kind", ["pt", "pt2", "spec"])
@pytest.mark.parametrize("how", ["truncated", "garbage", "flipped", "empty"])
def test_damaged_file_raises(artifacts: dict[str, Path], kind: str, how: str) -> None:
    src = artifacts[kind]
    suffix = ".pt2" if kind == "pt2" else ".pt"
    bad = _damaged(src, artifacts["dir"] / f"bad_{kind}_{how}{suffix}", how)
    loader = {"pt": load_torchscript, "pt2": load_torch_export, "spec": load_spec}[kind]
    for fn in (loader, load_predictor):
        with pytest.raises(NapasError) as err:
            fn(bad)
        assert str(bad) in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("kind", ["pt", "pt2"])
def test_incompatible_meta_raises(artifacts: dict[str, Path], kind: str) -> None:
    src = artifacts[kind]
    d = artifacts["dir"]
    v2 = _rewrite_meta(src, d / f"v2.{kind}", format_version=2)
    with pytest.raises(NapasError, match=f"{v2}.*incompatible format_version 2"):
        load_predictor(v2)
    layout = _rewrite_meta(src, d / f"layout.{kind}", input_names=["x_T_M", "y_T_M"])
    with pytest.raises(NapasError, match="input layout"):
        load_predictor(layout)


def test_pickled_payload_in_pt2_refused(artifacts: dict[str, Path]) -> None:
    """A .pt2 whose weights config asks for unpickling is refused before torch sees it."""
    src, dst = artifacts["pt2"], artifacts["dir"] / "pickled.pt2"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename.endswith("model_weights_config.json"):
                cfg = json.loads(data)
                for entry in cfg["config"].values():
                    entry["use_pickle"] = True
                data = json.dumps(cfg).encode()
            zout.writestr(info, data)
    with pytest.raises(NapasError, match="refusing to unpickle"):
        load_torch_export(dst)


def test_missing_file_raises(tmp_path: Path) -> None:
    for fn in (load_torchscript, load_torch_export, load_spec, load_predictor):
        with pytest.raises(NapasError, match="does not exist"):
            fn(tmp_path / "nope.pt")


# ---------------------------------------------------------------------- loaders, metadata
def test_load_predictor_dispatch(artifacts: dict[str, Path]) -> None:
    spec = load_spec(artifacts["spec"])
    w = in_domain_inputs(64)
    y_ref = reference_predict(spec, w)
    for key, kind in (("pt", "torchscript"), ("pt2", "torch_export"), ("spec", "spec")):
        loaded = load_predictor(artifacts[key])
        assert loaded.kind == kind
        assert_parity(loaded.predict(w), y_ref)
        y, ood = loaded.predict_checked(w)
        assert_parity(y, y_ref)
        assert not ood.any()
        assert loaded.meta["dataset_sha256"] == "ab" * 32


def test_meta_contents(artifacts: dict[str, Path]) -> None:
    _, meta = load_torchscript(artifacts["pt"])
    for key in (
        "kernel",
        "hyperparameters",
        "input_names",
        "input_units",
        "input_mean",
        "input_scale",
        "domain_low",
        "domain_high",
        "package_version",
        "dataset_sha256",
        "format_version",
        "clamp",
    ):
        assert key in meta, key
    assert meta["input_units"] == ["m", "m", "m", "m", "m", "rad", "rad", "rad"]
    assert meta["hyperparameters"]["linear_variance"] == [0.3, 0.5]
    assert meta["metadata"]["hyperparameters"] == {"noise_variance": 0.01}


# ---------------------------------------------------------------------- torch-only load
_STANDALONE = r"""
import json, sys, warnings
import torch
warnings.filterwarnings("ignore", category=DeprecationWarning)
pt, pt2, wfile = sys.argv[1:4]
w = torch.load(wfile, weights_only=True)
extra = {"meta.json": ""}
m = torch.jit.load(pt, _extra_files=extra)
meta = json.loads(extra["meta.json"])
y_ts = m(w)
y_ck, ood = m.forward_checked(w)
extra2 = {"meta.json": ""}
f = torch.export.load(pt2, extra_files=extra2).module()
y_ex, ood_ex = f(w)
y_one, _ = f(w[:1])
assert "napas_gpt" not in sys.modules, "napas_gpt was imported"
assert "gpytorch" not in sys.modules, "gpytorch was imported"
print(json.dumps({
    "ts": y_ts.tolist(), "ex": y_ex.tolist(), "one": y_one.tolist(),
    "ood": ood.tolist() + ood_ex.tolist(),
    "kernel": meta["kernel"], "kernel2": json.loads(extra2["meta.json"])["kernel"],
}))
"""


def test_load_without_napas_gpt(artifacts: dict[str, Path]) -> None:
    spec = load_spec(artifacts["spec"])
    w = in_domain_inputs(16)
    wfile = artifacts["dir"] / "w.pt"
    torch.save(torch.from_numpy(w), wfile)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            _STANDALONE,
            str(artifacts["pt"]),
            str(artifacts["pt2"]),
            str(wfile),
        ],
        capture_output=True,
        text=True,
        cwd=artifacts["dir"],
        env=env,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    y_ref = reference_predict(spec, w)
    assert_parity(np.array(out["ts"]), y_ref)
    assert_parity(np.array(out["ex"]), y_ref)
    assert_parity(np.array(out["one"]), y_ref[:1])
    assert out["kernel"] == out["kernel2"] == "linear_rbf"
    assert not any(out["ood"])
