"""napas_gpt.sim.result: a batch of runs, its errors, and each element as a log file whose
constant-velocity runs, units and feedforward label survive the round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from napas_gpt.data.log import load_log, save_log
from napas_gpt.data.signals import runs_to_mask
from napas_gpt.errors import NapasError
from napas_gpt.sim.result import SimResult


def _result(batch: int = 2, n: int = 40) -> SimResult:
    gen = torch.Generator().manual_seed(0)

    def sig() -> torch.Tensor:
        return torch.randn(batch, n, 6, generator=gen, dtype=torch.float64) * 1e-6

    cv = np.zeros(n, dtype=bool)
    cv[5:15] = cv[25:35] = True
    return SimResult(
        t=np.arange(n) / 2000.0,
        ref=sig(),
        q=sig(),
        q_meas=sig(),
        q_cm=sig(),
        q_cm_true=sig(),
        f_fb=sig(),
        f_ff=sig(),
        f_dist=torch.zeros(batch, n, dtype=torch.float64),
        f_effects=sig(),
        measurement_error=sig(),
        constant_velocity=cv,
        labels=["none", "gp"][:batch],
        sample_rate=2000.0,
        info={"method": "lifted", "tensor": torch.zeros(1)},
        meta={"feedforward": [{"kind": "none"}, {"kind": "gp"}][:batch], "plant": "rigid"},
    )


def test_errors_are_reference_minus_measured_and_true_pose():
    r = _result()
    assert torch.equal(r.error, r.ref - r.q_meas) and torch.equal(r.true_error, r.ref - r.q)
    assert r.batch == 2


def test_each_batch_element_is_a_log_that_round_trips(tmp_path):
    r = _result()
    log = r.to_log(index=1, meta={"seed": 7})
    assert np.array_equal(log.q, r.q_meas[1].numpy()) and np.array_equal(log.f_ff, r.f_ff[1])
    assert log.meta["label"] == "gp" and log.meta["feedforward"] == {"kind": "gp"}
    assert log.meta["plant"] == "rigid" and log.meta["seed"] == 7
    assert log.meta["simulation"] == {"method": "lifted"}  # non-JSON values are left out
    back = load_log(save_log(log, tmp_path / "run.npz"))
    mask = runs_to_mask(back.meta["constant_velocity"], len(back))
    assert np.array_equal(mask, r.constant_velocity)
    assert np.array_equal(back.ref, log.ref) and back.meta["units"]["q"].startswith("m, m")


def test_an_index_outside_the_batch_is_one_line():
    with pytest.raises(NapasError, match="index 2 outside the batch of 2"):
        _result().to_log(index=2)
