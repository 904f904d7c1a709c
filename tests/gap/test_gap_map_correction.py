"""The in-motion map correction table (napas_gpt.gap.map_correction)."""

import numpy as np
import pytest
import torch

from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation_table import table_value
from napas_gpt.gap.map_correction import fit_map_correction, missed_force

FS = 1000.0


def _raster_log(force, noise: float = 0.0, seed: int = 0) -> ClosedLoopLog:
    """A raster over 20 x 20 mm at 10 mm/s whose z feedback supplies ``force(x, y)``
    (the stage tracks perfectly), with white force noise of ``noise`` N rms."""
    rows = []
    for i, y in enumerate(np.linspace(0.0, 0.02, 11)):
        x = np.linspace(0.0, 0.02, 2001)
        rows.append(np.stack([x if i % 2 == 0 else x[::-1], np.full_like(x, y)], axis=1))
    xy = np.concatenate(rows)
    n = len(xy)
    ref = np.zeros((n, 6))
    ref[:, :2] = xy
    f_fb = np.zeros((n, 6))
    f_fb[:, 2] = force(xy[:, 0], xy[:, 1]) + noise * np.random.default_rng(seed).normal(size=n)
    zeros = np.zeros((n, 6))
    return ClosedLoopLog(
        np.arange(n) / FS, ref, ref.copy(), zeros, f_fb, zeros, {"sample_rate": FS}, "raster"
    )


def _ripple(x, y):
    return 0.3 * np.sin(2 * np.pi * x / 0.027) * np.cos(2 * np.pi * y / 0.027) + 0.1


def test_the_table_learns_the_force_the_feedback_supplied():
    log = _raster_log(_ripple, noise=0.05)
    table, fit = fit_map_correction(log, axis="z", mass=9.4, spacing_m=0.001, smoothing=1e-7)
    assert fit["left_rms"] < 0.06 < 0.12 < fit["missed_rms"]
    x = torch.tensor([0.004, 0.011, 0.0155])
    y = torch.tensor([0.006, 0.014, 0.002])
    value, unsupported = table_value(table, x, y)
    # u = -M, and M = -f_fb here: the table supplies what the feedback did
    np.testing.assert_allclose(value.numpy(), _ripple(x.numpy(), y.numpy()), atol=0.02)
    assert not unsupported.any()
    # beyond the raster the edge nodes had no data: flagged, whatever the smooth fill
    _, off = table_value(table, torch.tensor([0.01, -0.01]), torch.tensor([0.025, 0.01]))
    assert off.all() and not table.supported.all()


def test_other_compensation_is_not_counted_twice():
    log = _raster_log(_ripple)
    other = np.zeros((len(log), 6))
    other[:, 2] = 0.1  # the constant part is already compensated
    table, _ = fit_map_correction(
        log, axis="z", mass=9.4, spacing_m=0.001, smoothing=1e-7, other=other
    )
    value, _ = table_value(table, torch.tensor([0.004]), torch.tensor([0.006]))
    assert value.item() == pytest.approx(_ripple(0.004, 0.006) - 0.1, abs=0.01)


def test_missed_force_is_the_rigid_body_balance():
    log = _raster_log(lambda x, y: 0.0 * x)
    log.q[:, 2] += 1e-6 * np.sin(np.arange(len(log)) / 50.0)
    m = missed_force(log, 2, 9.4)
    e = log.q[:, 2] - log.ref[:, 2]
    np.testing.assert_allclose(m[2:], 9.4 * np.diff(e, 2) * FS**2, rtol=1e-9, atol=1e-15)
    assert np.isnan(m[:2]).all()


def test_bad_arguments_are_one_line_errors():
    log = _raster_log(_ripple)
    with pytest.raises(NapasError, match="spacing_m > 0"):
        fit_map_correction(log, axis="z", mass=9.4, spacing_m=0.0, smoothing=0.0)
    with pytest.raises(NapasError, match="axis 'w'"):
        fit_map_correction(log, axis="w", mass=9.4, spacing_m=0.001, smoothing=0.0)
    with pytest.raises(NapasError, match="must be positions"):
        fit_map_correction(
            log, axis="z", mass=9.4, spacing_m=0.001, smoothing=0.0, signals=("vel_x", "pos_y")
        )
