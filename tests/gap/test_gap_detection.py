"""Detection limits: the z statistic at the threshold, and unobservable terms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from gap_helpers import FS, equivalent_force_noise, noise_part

from napas_gpt.gap.detection import axis_limits, detection_limits
from napas_gpt.gap.fit import CandidateSet, noise_product_var
from napas_gpt.gap.generic_candidates import Offset, TimeDrift
from napas_gpt.gap.noise import estimate_noise
from napas_gpt.gap.terms import Basis, Candidate, place_columns


class _SensorOffset(Candidate):
    """A constant position-sensor offset: the loop tracks it away (m D2 s = 0)."""

    name = "sensor_offset"
    kind = "sensor"
    enters = "measurement"

    def basis_names(self, nonlinear):
        return ["offset_z"]

    def basis(self, signals, nonlinear):
        return Basis(place_columns(signals.q, [(2, np.ones(len(signals)))]), ["offset_z"])


@pytest.fixture(scope="module")
def part():
    n = 8000
    noise = estimate_noise(
        equivalent_force_noise(20000, 0.01, 5e-9, 3), [(2, 20000)], FS, (20.0, 0.45), 50.0, 512
    )
    return noise_part(equivalent_force_noise(n, 0.01, 5e-9, 7), noise)


def test_limit_is_the_amplitude_where_z_reaches_the_threshold(part):
    z_crit = 5.0
    cand = TimeDrift(degree=1, axes="z")
    limits = detection_limits([cand], {}, part, z_crit)
    entry = limits["drift"]["z"]
    theta = entry["params"]["drift_z_t1"]
    block = CandidateSet([cand], [{}]).blocks(part, {})[0]
    phi = block.free[2][:, 0]
    p = np.zeros((len(phi), 6))
    p[:, 2] = theta * phi
    z = float(theta**2 * phi @ phi) / (2.0 * math.sqrt(noise_product_var(p, part)))
    assert z == pytest.approx(z_crit, rel=1e-6)
    assert entry["observable"] and entry["force_rms_limit"] > 0


def test_a_tracked_away_sensor_offset_is_unobservable(part):
    limits = detection_limits([_SensorOffset(), Offset(axes="z")], {}, part, 5.0)
    assert limits["sensor_offset"]["z"]["observable"] is False
    assert limits["offset"]["z"]["observable"] is True
    per_axis = axis_limits(limits, ["sensor_offset", "offset"])
    assert per_axis["z"] == limits["offset"]["z"]["force_rms_limit"] and per_axis["x"] is None


def test_axis_limit_leaves_out_a_candidate_the_per_log_map_absorbs():
    entry = {"force_rms_limit": 0.001, "observable": True}
    limits = {
        "eddy_damping": {"z": dict(entry, force_rms_limit=0.002)},
        "gain_error": {"z": dict(entry, force_rms_limit=0.05, confounded_with="map+offset")},
    }
    assert axis_limits(limits, ["eddy_damping", "gain_error"])["z"] == 0.002
    del limits["gain_error"]["z"]["confounded_with"]
    assert axis_limits(limits, ["eddy_damping", "gain_error"])["z"] == 0.05
