"""Each layout through scripts/import_data.py gives the canonical file it came from; through
the gap diagnosis and scripts/diagnose.py (log_mapping=) and scripts/train.py (data.mapping=)
it gives the same report and metrics as the canonical file. The scripts run in-process
(a subprocess costs ~30 s of imports on a busy host)."""

from __future__ import annotations

import importlib.util
import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
from lab_helpers import (
    LAYOUTS,
    assert_same_grid,
    assert_same_log,
    lab_grid_tree,
    quantized_grid,
    quantized_log,
    random_log,
    write_layout,
)

from napas_gpt.data import lab
from napas_gpt.data.dataset import load_dataset, save_dataset
from napas_gpt.data.lab.writers import save_mat
from napas_gpt.data.log import load_log
from napas_gpt.io import json_safe

ROOT = Path(__file__).resolve().parents[3]


def _run(monkeypatch, script: str, *args: str) -> None:
    monkeypatch.setattr(sys, "argv", [f"{script}.py", *args])
    try:
        runpy.run_path(str(ROOT / "scripts" / f"{script}.py"), run_name="__main__")
    except SystemExit as done:  # Hydra's app returns normally; exit_on_user_error exits 2
        assert done.code in (None, 0), f"{script}.py exited {done.code}"


def _same(a, b, path: str = "") -> None:
    """Equal JSON values (the logs are on the exact-conversion grid of ``quantized_log``, so
    every layout's arrays are bit-identical), wall-clock timings skipped."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), path
        for k in a:
            if "timing" not in k and "seconds" not in k and "latency" not in k:
                _same(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{path}[{i}]")
    else:
        assert a == b, (path, a, b)


# ------------------------------------------------------------------ import_data.py
@pytest.mark.parametrize("layout", LAYOUTS)
def test_import_data_script_writes_the_canonical_file(tmp_path, monkeypatch, capsys, layout):
    log = random_log(n=120)
    path, mapping = write_layout(log, layout, tmp_path)
    out = tmp_path / "out" / "run42.npz"
    _run(
        monkeypatch,
        "import_data",
        f"in={path}",
        f"mapping={mapping}",
        f"out={out}",
        f"hydra.run.dir={tmp_path}/h",
    )
    printed = capsys.readouterr().out
    assert "closed-loop log: 120 samples, 0.0595 s at 2000 Hz" in printed
    assert (
        "resampled: none" in printed and "defaulted: none" in printed and f"wrote {out}" in printed
    )
    assert_same_log(load_log(out), log, exact=True)


def test_import_data_script_grid_and_summary_ranges(tmp_path, monkeypatch, capsys, data):
    ds = quantized_grid(data[0])
    path = save_mat(tmp_path / "g.mat", lab_grid_tree(ds), "7.3")
    out = tmp_path / "g.npz"
    _run(
        monkeypatch,
        "import_data",
        f"in={path}",
        "mapping=lab_example",
        f"out={out}",
        f"hydra.run.dir={tmp_path}/h",
    )
    printed = capsys.readouterr().out
    assert f"grid dataset: {len(ds)} points, 3 repetition(s) [0, 1, 2]" in printed
    line = next(ln for ln in printed.splitlines() if ln.strip().startswith("w ") and "x_T_M" in ln)
    lo, hi = (float(v) for v in line.split()[3:5])
    assert lo == pytest.approx(ds.w[:, 0].min(), rel=1e-5) and hi == pytest.approx(
        ds.w[:, 0].max(), rel=1e-5
    )
    assert_same_grid(load_dataset(out), ds)


def test_import_data_defaults_and_resampling_are_printed(tmp_path, monkeypatch, capsys):
    from lab_helpers import dspace_tree

    log = random_log(n=241)
    tree = dspace_tree(log, cm_time=log.t[::10], cm=log.q_cm[::10])
    path = save_mat(tmp_path / "d.mat", tree)
    _run(
        monkeypatch,
        "import_data",
        f"in={path}",
        "mapping=dspace_example",
        f"hydra.run.dir={tmp_path}/h",
    )
    printed = capsys.readouterr().out
    assert "resampled:\n  - q_cm: 're:Airmount/.*x$' (Model Root/Airmount/cm_x)" in printed
    assert "25 samples, 200 Hz); linearly interpolated onto the 2000 Hz base" in printed


# ------------------------------------------------------------------ the gap diagnosis
def _gap_helpers():
    if "gap_helpers" not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            "gap_helpers", ROOT / "tests" / "gap" / "gap_helpers.py"
        )
        module = importlib.util.module_from_spec(spec)
        sys.modules["gap_helpers"] = module
        spec.loader.exec_module(module)
    return sys.modules["gap_helpers"]


@pytest.fixture(scope="module")
def closed_loop():
    """Two 3-s closed-loop logs of the engine (rigid body + noise) and the canonical
    diagnosis of the first."""
    from napas_gpt.gap import diagnose
    from napas_gpt.sim.control import design_controller

    helpers = _gap_helpers()
    controller = design_controller()
    logs = []
    for seed in (1, 2):
        log = quantized_log(helpers.synthetic_log(controller, seconds=3.0, noise=5e-9, seed=seed))
        log.meta["controller"] = {"bandwidth_hz": 9.5, "fs": controller.fs}
        logs.append(log)
    return logs, json_safe(diagnose(logs[0]).to_dict())


@pytest.mark.parametrize("layout", LAYOUTS)
def test_diagnosis_of_each_layout_is_the_canonical_one(tmp_path, closed_loop, layout):
    from napas_gpt.gap import diagnose

    (log, _), want = closed_loop
    path, mapping = write_layout(log, layout, tmp_path)
    if layout == "csv":  # a CSV file has no meta: the lab's mapping gives the controller
        mapping = tmp_path / "mylab.yaml"
        mapping.write_text(
            "defaults: [csv_example, _self_]\n"
            "meta:\n  controller: {bandwidth_hz: 9.5, fs: 2000.0}\n  source: test\n"
        )
    got = json_safe(diagnose(lab.load_log(path, mapping=str(mapping))).to_dict())
    got = json.loads(json.dumps(got).replace(str(path), "<memory>"))
    _same(got, want)


def test_diagnose_script_with_log_mapping(tmp_path, monkeypatch, closed_loop):
    """diagnose.py real=<v7.3 Simulink file> heldout=<another> log_mapping=...: the report of
    the canonical logs."""
    from napas_gpt.gap import diagnose

    logs, _ = closed_loop
    files = []
    for i, log in enumerate(logs):
        (tmp_path / str(i)).mkdir()
        files.append(write_layout(log, "simulink_v73", tmp_path / str(i))[0])
    out = tmp_path / "run"
    args = [f"real={files[0]}", f"heldout={files[1]}", "log_mapping=simulink_example"]
    _run(monkeypatch, "diagnose", *args, f"hydra.run.dir={out}")
    text = (out / "gap_report.json").read_text()
    got = json.loads(text.replace(str(files[0]), "<memory>").replace(str(files[1]), "<memory>"))
    want = json.loads(json.dumps(json_safe(diagnose(*logs).to_dict())))
    assert got["data"]["split"]["mode"] == "second log"
    _same(got, want)


# ------------------------------------------------------------------ train.py
def test_train_script_with_data_mapping(tmp_path, monkeypatch, data):
    ds = quantized_grid(data[0])
    files = {
        "canonical": [f"data.path={save_dataset(ds, tmp_path / 'g.npz')}"],
        "lab_example": [
            f"data.path={save_mat(tmp_path / 'g.mat', lab_grid_tree(ds), '7.3')}",
            "data.mapping=lab_example",
        ],
    }
    quick = [
        "model=exact",
        "kernel=rbf",
        "data.n_train=80",
        "train.max_iter=2",
        "train.min_iter=2",
        "train.warm_start_points=0",
        "train.progress=false",
    ]
    metrics = {}
    for name, args in files.items():
        out = tmp_path / name
        _run(monkeypatch, "train", *args, *quick, f"hydra.run.dir={out}")
        text = (out / "metrics.json").read_text()
        metrics[name] = json.loads(text.replace(args[0].split("=", 1)[1], "<grid>"))
    assert set(metrics["canonical"]) >= {"bfr_val", "kernel"}
    _same(metrics["lab_example"], metrics["canonical"])
    assert np.isfinite(metrics["canonical"]["bfr_val"])
