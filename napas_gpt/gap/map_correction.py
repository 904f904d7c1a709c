r"""The learned map's error along a flown path, as a compensation table (in-motion correction).

On a real machine the largest z gap in motion is usually the learned static map's own
error along the path: the diagnosis reports it as the generic finding "learned static map
error on z" and says it does not transfer between paths (:mod:`napas_gpt.gap.local_map`).
No monomial of the reference represents it (its detail is at the magnet pitch), but along a
path that is flown again it is a function of the reference position, and the flown log
measures it. With the rigid body ``m D_2 q = A (f_fb + f_ff + d)`` of the ZOH plant
(:mod:`napas_gpt.gap.equivalent_force`), the force the feedforward missed beyond the
rigid-body term ``m a_ref``, seen through the ZOH average ``A``, is

.. math::
    A M = m D_2 (q - r) - A f_{fb}

(``r`` the reference; exact up to ``m (D_2 r - A a_{ref})``, nil for a smooth reference).
The table ``T(x, y)`` on the axis is fitted by least squares to ``-(A M + A u_other)`` over
the log's samples, against the reference position ``A r_{x,y}`` (the same average):
``u_other`` is what the rest of the compensation already adds there, so nothing is
compensated twice. A first-difference penalty ``lambda N ||D V||^2`` fills the nodes the
path does not pin down with a smooth surface; nodes next to no sample are marked
unsupported, so the exported table flags a reference off the learned path as out of its
domain.

What it learns is whatever is a function of the position along *this* path: the map's
error, and a loop effect that repeats with the path (a velocity profile flown again). What
changes from run to run (drift, the air-mount motion, noise) it cannot learn, so its
benefit is measured on a new flight with another noise and air-mount realisation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix, diags, identity, kron, vstack
from scipy.sparse.linalg import spsolve

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation_table import CompensationTable
from napas_gpt.gap.equivalent_force import to_gap_domain, zoh_average

__all__ = ["MAP_CORRECTION_EFFECT", "fit_map_correction", "missed_force"]

MAP_CORRECTION_EFFECT = "static_map_per_log"
"""The effect name a map-correction table carries: the diagnosis' generic term it answers."""


def missed_force(log: ClosedLoopLog, axis: int, mass: float) -> np.ndarray:
    """``A M`` (T,) [N]: the force the feedforward missed on ``axis`` (module docstring);
    NaN for the first two samples."""
    e = log.q[:, axis] - log.ref[:, axis]
    return to_gap_domain(e, "measurement", mass, 1.0 / log.sample_rate) - zoh_average(
        log.f_fb[:, axis]
    )


def _bilinear(s1: np.ndarray, s2: np.ndarray, grid: dict[str, Any]) -> csr_matrix:
    """(N, n1 n2) interpolation weights of the points on the grid's nodes (row-major)."""
    n1, n2 = grid["shape"]
    g1 = np.clip((s1 - grid["origin"][0]) / grid["step"][0], 0.0, n1 - 1)
    g2 = np.clip((s2 - grid["origin"][1]) / grid["step"][1], 0.0, n2 - 1)
    i1 = np.minimum(np.floor(g1).astype(np.int64), n1 - 2)
    i2 = np.minimum(np.floor(g2).astype(np.int64), n2 - 2)
    f1, f2 = g1 - i1, g2 - i2
    k = i1 * n2 + i2
    cols = np.stack([k, k + n2, k + 1, k + n2 + 1], axis=1).ravel()
    vals = np.stack([(1 - f1) * (1 - f2), f1 * (1 - f2), (1 - f1) * f2, f1 * f2], axis=1).ravel()
    rows = np.repeat(np.arange(len(s1)), 4)
    return coo_matrix((vals, (rows, cols)), shape=(len(s1), n1 * n2)).tocsr()


def _differences(n1: int, n2: int) -> csr_matrix:
    """First differences along both grid directions (row-major nodes)."""

    def d(n: int) -> Any:
        return diags([-np.ones(n - 1), np.ones(n - 1)], [0, 1], shape=(n - 1, n))

    return vstack([kron(d(n1), identity(n2)), kron(identity(n1), d(n2))]).tocsr()


def fit_map_correction(
    log: ClosedLoopLog,
    *,
    axis: str,
    mass: float,
    spacing_m: float,
    smoothing: float,
    other: np.ndarray | None = None,
    signals: Sequence[str] = ("pos_x", "pos_y"),
) -> tuple[CompensationTable, dict[str, float]]:
    """The table ``T`` on ``axis`` over the reference ``signals`` (two positions, node
    ``spacing_m`` [m]) that cancels what the feedforward missed along ``log`` (module
    docstring), and its fit: ``missed_rms``, ``table_rms`` (the table along the log) and
    ``left_rms`` [N] (in-sample, about the mean, over the samples used; what is left is
    mostly the wideband noise no table follows), ``samples``, ``nodes``, ``supported_nodes``.

    ``mass``: the axis' feedforward mass [kg]; ``other`` (T, 6): the rest of the
    compensation along the log [N, N m] (None: nothing else); ``smoothing``: ``lambda``.
    """
    where = f"map correction of {log.source}"
    if axis not in AXIS_NAMES:
        raise NapasError(f"{where}: axis {axis!r} is not one of {list(AXIS_NAMES)}")
    if not (spacing_m > 0 and smoothing >= 0 and mass > 0):
        raise NapasError(
            f"{where}: needs spacing_m > 0, smoothing >= 0 and mass > 0,"
            f" got {spacing_m}, {smoothing}, {mass}"
        )
    a = AXIS_NAMES.index(axis)
    columns = []
    for s in signals:
        kind, _, name = s.partition("_")
        if kind != "pos" or name not in ("x", "y", "z"):
            raise NapasError(f"{where}: table signals must be positions (pos_x, ...), got {s!r}")
        r = log.ref[:, AXIS_NAMES.index(name)]
        columns.append(np.concatenate([[np.nan, np.nan], 0.5 * (r[1:-1] + r[:-2])]))
    target = -missed_force(log, a, float(mass))
    if other is not None:
        target = target - np.asarray(other, np.float64)[:, a]
    keep = np.isfinite(target) & np.isfinite(columns[0]) & np.isfinite(columns[1])
    if int(keep.sum()) < 16:
        raise NapasError(f"{where}: fewer than 16 finite samples to fit")
    s1, s2, y = columns[0][keep], columns[1][keep], target[keep]
    h = float(spacing_m)
    origin = np.array([s1.min() - h, s2.min() - h])
    shape = (
        int(np.ceil((s1.max() + h - origin[0]) / h)) + 1,
        int(np.ceil((s2.max() + h - origin[1]) / h)) + 1,
    )
    grid = {"origin": origin, "step": np.array([h, h]), "shape": shape}
    design = _bilinear(s1, s2, grid)
    penalty = _differences(*shape)
    normal = design.T @ design + float(smoothing) * len(y) * (penalty.T @ penalty)
    # A tiny ridge keeps the system definite when smoothing is 0 and a node has no data.
    normal = normal + 1e-12 * len(y) * identity(normal.shape[0])
    values = spsolve(normal.tocsc(), design.T @ y)
    supported = np.asarray(np.abs(design).sum(axis=0)).ravel() > 0
    along = design @ values
    fit = {
        "missed_rms": float(np.sqrt(np.mean((y - y.mean()) ** 2))),
        "table_rms": float(np.sqrt(np.mean((along - along.mean()) ** 2))),
        "left_rms": float(np.sqrt(np.mean((y - along) ** 2))),
        "samples": int(keep.sum()),
        "nodes": int(values.size),
        "supported_nodes": int(supported.sum()),
    }
    table = CompensationTable(
        axis,
        (str(signals[0]), str(signals[1])),
        origin,
        grid["step"],
        values.reshape(shape),
        supported.reshape(shape),
        MAP_CORRECTION_EFFECT,
        f"in-motion map correction: -(m D2(q - r) - A f_fb) on {axis} fitted along"
        f" {log.source}, node spacing {h:g} m",
    )
    return table, fit
