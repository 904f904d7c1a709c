"""Lab-layout builders for the data.lab tests: a canonical log / grid on an exact binary
grid, written in each layout (flat npz/mat, Simulink, dSPACE, CSV), and exact comparisons."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from napas_gpt.data.dataset import GridDataset
from napas_gpt.data.lab.writers import (
    dspace_recorder,
    save_csv,
    save_mat,
    simulink_struct,
)
from napas_gpt.data.log import LOG_CHANNELS, ClosedLoopLog, save_log

AXES = ("x", "y", "z", "rx", "ry", "rz")
Q_ORDER = [1, 0, 2, 5, 4, 3]  # simulink_example's meas_pose columns: y, x, z, rz, ry, rx
CM = ("x", "y", "z", "chi", "psi", "zeta")


def _grid(a: np.ndarray, bits: int) -> np.ndarray:
    return np.round(np.asarray(a) * 2.0**bits) / 2.0**bits


def quantized_log(log: ClosedLoopLog) -> ClosedLoopLog:
    """``log`` on a binary grid fine enough to change nothing (2^-44 m ~ 6e-14 m; q_cm
    2^-48) on which the mm / mrad / um / urad conversions are exact in floating point: x * 1e3
    is then exact and (x * 1e3) * 1e-3 rounds back to x. So every layout gives the very same
    arrays, and the reports can be compared exactly (also for a CSV's time in ms)."""
    out = {k: _grid(getattr(log, k), 44) for k in ("ref", "q", "f_fb", "f_ff")}
    t = log.t[0] + np.arange(len(log)) / log.sample_rate  # k / fs: exact through ms and back
    return ClosedLoopLog(t, q_cm=_grid(log.q_cm, 48), meta=dict(log.meta), **out)


def random_log(
    n: int = 240, fs: float = 2000.0, seed: int = 0, t0: float = 0.0, exact: bool = True
) -> ClosedLoopLog:
    """A canonical log with values at the stage's scales (cm, mrad, um, N); ``exact``: on
    the grid of :func:`quantized_log`."""
    rng = np.random.default_rng(seed)

    def pose(lin: float, ang: float) -> np.ndarray:
        a = rng.normal(size=(n, 6))
        a[:, :3] *= lin
        a[:, 3:] *= ang
        return a

    f_ff = rng.normal(0, 0.5, (n, 6))
    f_ff[:, 2] += 92.2
    meta = {"sample_rate": fs, "controller": {"bandwidth_hz": 9.5, "fs": fs}, "source": "test"}
    log = ClosedLoopLog(
        t0 + np.arange(n) / fs,
        pose(0.02, 1e-4),
        pose(0.02, 1e-4),
        pose(5e-6, 5e-6),
        rng.normal(0, 1, (n, 6)),
        f_ff,
        meta,
    )
    return quantized_log(log) if exact else log


def mm_mrad(a: np.ndarray) -> np.ndarray:
    return np.asarray(a) * 1e3  # m -> mm and rad -> mrad alike


# ------------------------------------------------------------------ lab layouts of a log
def simulink_tree(log: ClosedLoopLog) -> dict:
    """conf/data/log_mapping/simulink_example.yaml's model: To Workspace, Structure With Time."""
    t = log.t
    return {
        "ref_pose": simulink_struct(t, mm_mrad(log.ref), "ref", "model/ref"),
        "meas_pose": simulink_struct(t, mm_mrad(log.q)[:, Q_ORDER], "q", "model/q"),
        "cm_pose": simulink_struct(t, log.q_cm * 1e6, "cm", "model/cm"),
        "ctrl_wrench": simulink_struct(t, np.column_stack([log.f_fb, log.f_ff]), "", "model/w"),
        "meta": json.dumps(log.meta),
    }


def simulink_array_tree(log: ClosedLoopLog) -> dict:
    """The same model with Save format "Array" (simulink_array_example.yaml) and tout."""
    return {
        "tout": log.t[:, None],
        "ref_pose": mm_mrad(log.ref),
        "meas_pose": mm_mrad(log.q)[:, Q_ORDER],
        "cm_pose": log.q_cm * 1e6,
        "ctrl_wrench": np.column_stack([log.f_fb, log.f_ff]),
        "meta": json.dumps(log.meta),
    }


def dspace_tree(log: ClosedLoopLog, cm_time: np.ndarray | None = None, cm=None) -> dict:
    """dspace_example.yaml's ControlDesk recording: one Y per axis, the air-mount estimate on
    its own raster (by default with the same time stamps)."""
    cm_time = log.t if cm_time is None else cm_time
    cm = log.q_cm if cm is None else cm
    signals = []
    for j, ax in enumerate(AXES):
        signals.append((f"Model Root/Setpoint/ref_{ax}", mm_mrad(log.ref[:, j]), "Host 2 kHz"))
        signals.append((f"Model Root/Sensors/q_{ax}", mm_mrad(log.q[:, j]), "Host 2 kHz"))
    for j, ax in enumerate(CM):
        signals.append((f"Model Root/Airmount/cm_{ax}", cm[:, j] * 1e6, "Airmount", "um"))
    for group, arr in (("Feedback", log.f_fb), ("Feedforward", log.f_ff)):
        for j, ax in enumerate(("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")):
            signals.append((f"Model Root/Controller/{group}/{ax}", arr[:, j], "Host 2 kHz"))
    rec = dspace_recorder({"Host 2 kHz": log.t, "Airmount": cm_time}, signals)
    return {"run42": rec, "meta": json.dumps(log.meta)}


def csv_columns(log: ClosedLoopLog) -> dict:
    """csv_example.yaml's export: time in ms, mm / mrad, one column per axis."""
    cols = {"time": log.t * 1e3}
    for prefix, arr, scale in (
        ("ref", log.ref, 1e3),
        ("q", log.q, 1e3),
        ("cm", log.q_cm, 1.0),
        ("fb", log.f_fb, 1.0),
        ("ff", log.f_ff, 1.0),
    ):
        for j, ax in enumerate(AXES):
            cols[f"{prefix}_{ax}"] = arr[:, j] * scale
    return cols


#: MAT layout -> (file name, tree builder, MAT version, mapping name).
MAT_LAYOUTS = {
    "simulink": ("sl.mat", simulink_tree, "7", "simulink_example"),
    "simulink_v73": ("sl73.mat", simulink_tree, "7.3", "simulink_example"),
    "simulink_array": ("arr.mat", simulink_array_tree, "7", "simulink_array_example"),
    "dspace": ("ds.mat", dspace_tree, "7", "dspace_example"),
    "dspace_v73": ("ds73.mat", dspace_tree, "7.3", "dspace_example"),
}
LAYOUTS = ("flat_npz", "flat_mat", *MAT_LAYOUTS, "csv")


def write_layout(log: ClosedLoopLog, layout: str, directory: Path) -> tuple[Path, str]:
    """``(file, mapping name)`` of ``log`` written in ``layout``."""
    d = Path(directory)
    if layout in ("flat_npz", "flat_mat"):
        return save_log(log, d / layout.replace("_", ".")), "canonical"  # flat.npz, flat.mat
    if layout == "csv":
        return save_csv(d / "log.csv", csv_columns(log)), "csv_example"
    name, tree, version, mapping = MAT_LAYOUTS[layout]
    return save_mat(d / name, tree(log), version), mapping


def assert_same_log(got: ClosedLoopLog, want: ClosedLoopLog, exact: bool = False) -> None:
    """Equal channels: ``exact`` bit for bit, else to 1e-12."""
    for key in LOG_CHANNELS:
        a, b = getattr(got, key), getattr(want, key)
        assert a.shape == b.shape, key
        if exact:
            np.testing.assert_array_equal(a, b, err_msg=key)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max(), err_msg=key)
    assert got.sample_rate == want.sample_rate


# ------------------------------------------------------------------ lab layout of a grid
def random_grid(seed: int = 0) -> GridDataset:
    rng = np.random.default_rng(seed)
    n = 60
    w = np.column_stack(
        [rng.uniform(0.0, 0.09, (n, 2)), rng.normal(0, 3e-6, (n, 3)), rng.normal(0, 4e-6, (n, 3))]
    )
    fz_ff = np.full(n, 92.2)
    y = rng.normal(0, 2.8, n)
    ds = GridDataset(w, fz_ff - y, fz_ff, np.repeat([0, 1, 2], n // 3), {"source": "test"})
    return quantized_grid(ds)


def quantized_grid(ds: GridDataset) -> GridDataset:
    """``ds`` with ``w`` on the grid of :func:`quantized_log` (exact mm / um / urad)."""
    w = np.column_stack([_grid(ds.w[:, :2], 44), _grid(ds.w[:, 2:], 48)])
    return GridDataset(w, ds.fz, ds.fz_ff, ds.experiment, dict(ds.meta), ds.source)


def lab_grid_tree(ds: GridDataset) -> dict:
    """grid_mapping/lab_example.yaml's export: pos in mm, cm in um / urad as z, x, y, chi, psi, zeta."""
    cm = np.column_stack([ds.w[:, 4], ds.w[:, 2], ds.w[:, 3], ds.w[:, 5:]]) * 1e6
    return {
        "pos": ds.w[:, :2] * 1e3,
        "cm": cm,
        "Fz_cmd": ds.fz[:, None],
        "Fz_ff": ds.fz_ff[None, :],  # a row vector, as MATLAB users often save
        "rep": ds.experiment[:, None].astype(float),
        "meta": json.dumps(ds.meta),
    }


def assert_same_grid(got: GridDataset, want: GridDataset) -> None:
    for key in ("w", "fz", "fz_ff", "experiment"):
        np.testing.assert_array_equal(getattr(got, key), getattr(want, key), err_msg=key)
