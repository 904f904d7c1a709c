"""Stage 2 of the attribution: the per-log map basis, the projection, loop effects beyond it."""

from __future__ import annotations

import numpy as np
import pytest
from gap_helpers import FS, equivalent_force_noise

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.gap.fit import LinearFit, PartData
from napas_gpt.gap.generic_candidates import Offset
from napas_gpt.gap.local_map import (
    local_map_columns,
    map_error_columns,
    map_force_rms,
    project_part,
)
from napas_gpt.gap.noise import estimate_noise
from napas_gpt.gap.signals import signals_from_log
from napas_gpt.testing import validation_move


def _moving_signals(n_extra: float = 1.0):
    waypoints = np.array([[0.02, 0.02], [0.07, 0.03], [0.05, 0.07]])
    traj = validation_move(waypoints, 1.0 / FS, lead_in=0.2, lead_out=n_extra)
    n = len(traj)
    ref = np.zeros((n, 6))
    ref[:, :2] = traj.pos
    log = ClosedLoopLog(
        t=np.arange(n) / FS,
        ref=ref,
        q=ref,
        q_cm=np.zeros((n, 6)),
        f_fb=np.zeros((n, 6)),
        f_ff=np.zeros((n, 6)),
        meta={"sample_rate": FS},
    )
    return signals_from_log(log, NAPAS_MASSES)


@pytest.fixture(scope="module")
def noise():
    x = equivalent_force_noise(20000, 0.01, 5e-9, 3)
    return estimate_noise(x, [(2, 20000)], FS, (20.0, 0.45), 50.0, 512)


def _part(target, sig, noise, name="p"):
    part = PartData(name, sig, target, [(2, len(target))])
    part.prepare(noise)
    return part


def test_spline_basis_is_a_partition_of_unity_on_the_path():
    sig = _moving_signals()
    cols = local_map_columns(sig, 0.02)
    assert np.all(cols >= 0.0)
    assert np.allclose(cols.sum(axis=1), 1.0, atol=1e-12)
    # Only the columns the path touches: far fewer than the stage's (0.12 m / 0.02 m + 3)^2.
    assert 0 < cols.shape[1] < 0.5 * (0.12 / 0.02 + 9) ** 2
    assert np.all(np.abs(cols).sum(axis=0) > 0)
    finer = local_map_columns(sig, 0.01)
    assert finer.shape[1] > cols.shape[1]


def test_projection_equals_the_joint_fit_and_the_refit_on_each_part(noise):
    """Frisch-Waugh-Lovell: a term fitted on the projected part is its joint fit with the
    per-log map, and its residual there is the residual with the map refitted."""
    sig = _moving_signals()
    n = len(sig)
    u, v = sig.xy[:, 0], sig.xy[:, 1]
    map_error = 0.05 * np.sin(2 * np.pi * u / 0.06) * np.cos(2 * np.pi * v / 0.08)
    acc = sig.ref_acc[:, 0]
    truth = np.zeros((n, 6))
    truth[:, 2] = map_error + 0.2 * acc
    target = truth + equivalent_force_noise(n, 0.01, 5e-9, 11)
    part = _part(target, sig, noise)
    projected, fitted = project_part(part, part.y, [2], 0.02)
    q = projected.projector[2]
    assert np.allclose(q.T @ projected.y[:, 2], 0.0, atol=1e-8)
    entries = np.zeros((n, 6, 1))
    entries[:, 2, 0] = acc
    term = projected.block(entries, None, "force")
    assert np.allclose(q.T @ term.free[2], 0.0, atol=1e-8)
    theta, ssr = LinearFit(projected).solve([term])
    # The same coefficient from the stacked joint least squares with the map's columns.
    joint = np.concatenate([part.block(entries, None, "force").free[2], _map_block(part)], axis=1)
    ref, *_ = np.linalg.lstsq(joint, part.y[:, 2], rcond=None)
    assert theta[0] == pytest.approx(ref[0], rel=1e-6)
    assert theta[0] == pytest.approx(0.2, rel=0.05)
    resid = part.y[:, 2] - joint @ ref
    assert ssr == pytest.approx(
        float(resid @ resid)
        + float(np.sum(projected.y[:, :2] ** 2))
        + float(np.sum(projected.y[:, 3:] ** 2)),
        rel=1e-6,
    )
    # The map absorbed the map error, not the acceleration term.
    assert np.sum(fitted[2] ** 2) > 0
    only_map = np.zeros((n, 6))
    only_map[:, 2] = map_error
    map_part = _part(only_map + equivalent_force_noise(n, 0.01, 5e-9, 12), sig, noise)
    assert map_force_rms(map_part, [], 2, 0.02) == pytest.approx(np.std(map_error), rel=0.2)


def test_map_error_follows_the_coil_pose_too(noise):
    """A map error linear in the coil's z pose, which the air mounts move during the log:
    the x-y splines alone leave it, the per-log nuisance removes it to the noise floor."""
    sig = _moving_signals()
    n = len(sig)
    rng = np.random.default_rng(5)
    sig.q_cm = sig.q_cm.copy()
    sig.q_cm[:, 2] = 2e-6 * np.cumsum(rng.standard_normal(n)) / np.sqrt(n)  # slow wander
    cols = map_error_columns(sig, 0.02)
    assert cols.shape[1] == local_map_columns(sig, 0.02).shape[1] + 4
    assert np.max(np.abs(cols[:, -4])) == pytest.approx(1.0) and not np.any(cols[:, -3:])
    target = np.zeros((n, 6))
    target[:, 2] = 2e5 * (sig.q_cm[:, 2] - sig.q_cm[:, 2].mean())  # 0.2 N per um
    target += equivalent_force_noise(n, 0.01, 5e-9, 13)
    part = _part(target, sig, noise)
    projected, _ = project_part(part, part.y, [2], 0.02)
    floor = _part(equivalent_force_noise(n, 0.01, 5e-9, 13), sig, noise)
    floor_energy = float(np.sum(project_part(floor, floor.y, [2], 0.02)[0].y[:, 2] ** 2))
    splines = _map_block(part)
    coef, *_ = np.linalg.lstsq(splines, part.y[:, 2], rcond=None)
    left_by_splines = float(np.sum((part.y[:, 2] - splines @ coef) ** 2))
    assert float(np.sum(projected.y[:, 2] ** 2)) == pytest.approx(floor_energy, rel=0.05)
    assert left_by_splines > 2.0 * floor_energy


def _map_block(part):
    cols = local_map_columns(part.signals, 0.02)
    entries = np.zeros((len(part.signals), 6, cols.shape[1]))
    entries[:, 2, :] = cols
    return part.block(entries, None, "force").free[2]


def test_generic_columns_join_the_per_log_nuisance(noise):
    sig = _moving_signals()
    n = len(sig)
    target = np.zeros((n, 6))
    target[:, 2] = 0.3  # a constant force: the per-log offset removes it
    target += equivalent_force_noise(n, 0.01, 5e-9, 12)
    part = _part(target, sig, noise)
    alone, _ = project_part(part, part.y, [2], 0.02)
    with_offset, _ = project_part(part, part.y, [2], 0.02, [Offset(axes=("z",))], {})
    before = float(np.sum(part.y[:, 2] ** 2))
    # The splines sum to one: the constant is in their span already; the offset's column
    # joins without changing what is removed (up to the rank cut).
    for p in (alone, with_offset):
        assert np.sum(p.y[:, 2] ** 2) < 0.05 * before
    assert np.sum(with_offset.y[:, 2] ** 2) == pytest.approx(np.sum(alone.y[:, 2] ** 2), rel=0.05)
