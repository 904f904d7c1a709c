"""Sim side: the nominal model matched to a log (rate, controller) and its re-simulation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gap_helpers import synthetic_log

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.controller_meta import ControllerMeta
from napas_gpt.errors import NapasError
from napas_gpt.gap.equivalent_force import mass_second_difference, zoh_average
from napas_gpt.gap.sim_model import build_sim_model, resimulate
from napas_gpt.sim.control import controller_meta

MASSES = np.asarray(NAPAS_MASSES)


def _nominal(log):
    return build_sim_model({"fs": 2000.0}, log)


def test_sample_rate_other_than_the_sims_is_an_error(controller):
    log = synthetic_log(controller)
    with pytest.raises(NapasError, match="sample_rate 2000 Hz differs from the sim's 1000 Hz"):
        build_sim_model({"fs": 1000.0}, log)
    assert build_sim_model({"fs": None}, log).fs == 2000.0  # null follows the log


def test_log_made_with_another_controller(controller):
    other = controller_meta(controller).to_dict()
    other["bandwidth_hz"] = [20.0] * 6
    log = synthetic_log(controller, meta={"controller": other})
    with pytest.raises(NapasError, match="another controller .*bandwidth_hz"):
        build_sim_model({"fs": 2000.0, "controller_mismatch": "error"}, log)
    for cfg in ({"fs": 2000.0}, {"fs": 2000.0, "controller_mismatch": "use_log"}):  # default
        model = build_sim_model(cfg, log)
        assert model.controller.axes[0].bandwidth_hz == 20.0
        assert model.controller_source == "log settings"
        assert any("rebuilt from the log" in note for note in model.notes)
    same = synthetic_log(controller, meta={"controller": controller_meta(controller).to_dict()})
    assert build_sim_model({"fs": 2000.0}, same).notes == []


def test_per_axis_bandwidths_cannot_be_rebuilt(controller):
    other = controller_meta(controller).to_dict()
    other["bandwidth_hz"] = [9.5, 9.5, 20.0, 9.5, 9.5, 9.5]
    log = synthetic_log(controller, meta={"controller": other})
    with pytest.raises(NapasError, match="per-axis bandwidths"):
        build_sim_model({"fs": 2000.0, "controller_mismatch": "use_log"}, log)


def test_controller_meta_round_trip_and_differences(controller):
    meta = controller_meta(controller)
    data = meta.to_dict()
    assert ControllerMeta.from_dict(data, "<log>") == meta
    assert ControllerMeta.from_dict(json.dumps(data), "<log>") == meta  # JSON text too
    # A scalar setting matches equal per-axis values; a missing one is not compared.
    partial = ControllerMeta.from_dict({"bandwidth_hz": 9.5, "fs": 2000.0}, "<log>")
    assert partial.differences(meta) == []
    faster = ControllerMeta.from_dict({**data, "lead_ratio": 5.0}, "<log>")
    assert faster.differences(meta, names=("log", "sim")) == [
        f"lead_ratio: log 5.0 vs sim {meta.lead_ratio}"
    ]


@pytest.mark.parametrize(
    "data, match",
    [
        ({"fs": 2000.0}, r"missing \['bandwidth_hz'\]"),
        ({"bandwidth_hz": 9.5, "fs": 2000.0, "gain": 3}, r"unknown key\(s\) \['gain'\]"),
        ({"bandwidth_hz": [9.5, 9.5], "fs": 2000.0}, "one value or 6"),
        ({"bandwidth_hz": 9.5, "fs": "fast"}, "fs must be a number"),
        ({"bandwidth_hz": -1.0, "fs": 2000.0}, "positive"),
        ("{not json", "not valid JSON"),
        ([1, 2], "must be a mapping"),
    ],
)
def test_bad_controller_meta_is_a_one_line_error(data, match):
    with pytest.raises(NapasError, match=match) as err:
        ControllerMeta.from_dict(data, "<log.npz>")
    assert "\n" not in str(err.value) and "<log.npz>" in str(err.value)


def test_zoh_average_and_second_difference_are_the_plant_relation(controller):
    # y[k] - 2y[k-1] + y[k-2] = Ts^2/(2m) (F[k-1] + F[k-2]) for the exact ZOH plant.
    log = synthetic_log(controller)
    model = _nominal(log)
    trace = resimulate(log, model)
    force = trace.f_fb + trace.f_ff - model.gravity_wrench
    lhs = mass_second_difference(trace.y, MASSES, 1 / controller.fs)
    assert np.allclose(lhs[2:], zoh_average(force)[2:], atol=1e-8)


def test_design_settings_at_another_rate_than_the_log_are_refused(controller):
    """A log resampled away from the rate its controller ran at (10 kHz, controller 2 kHz)
    was replayed with a controller redesigned at 10 kHz, and the diagnosis changed."""
    meta = controller_meta(controller).to_dict()
    log = synthetic_log(controller, meta={"controller": {**meta, "fs": 10000.0}})
    with pytest.raises(
        NapasError,
        match=r"meta.controller.fs 10000 Hz differs from the log's "
        r"sample_rate 2000 Hz \(a resampled log\?\); its design settings",
    ):
        build_sim_model({"fs": 2000.0}, log)
