"""Tests of napas_gpt.gap.payload: the z constant force checked against the payload's
weight that the x and y mass errors imply (numbers worked by hand)."""

from __future__ import annotations

import pytest

from napas_gpt.gap.payload import payload_weight_finding

G, M = 9.81, 9.4


def _findings(dm_x: float, dm_y: float, f0: float | None) -> list[dict]:
    out = [
        {"term": "mass_error", "axis": "x", "delta_mass": dm_x},
        {"term": "mass_error", "axis": "y", "delta_mass": dm_y},
        {"term": "drift", "axis": "z"},
    ]
    if f0 is not None:
        out.append({"term": "offset", "axis": "z", "value": f0})
    return out


def test_a_payload_alone_is_its_weight():
    # 0.282 kg on x and y: -2.766 N of weight; the z constant force -2.71 N is within 10 %.
    f = payload_weight_finding(_findings(0.284, 0.280, -2.71), M, G)
    assert f is not None and f["explained_by_weight"]
    assert f["weight_n"] == pytest.approx(-0.282 * G)
    assert f["beyond_weight_n"] == pytest.approx(-2.71 + 0.282 * G)
    assert "it is that weight" in f["text"]


def test_a_z_force_beyond_the_weight_reads_as_offset_or_gain_error():
    # A 1 % z gain error of m g = 0.922 N on top of the payload's -2.766 N.
    f0 = -0.282 * G + 0.01 * M * G
    f = payload_weight_finding(_findings(0.282, 0.282, f0), M, G)
    assert f is not None and not f["explained_by_weight"]
    assert f["beyond_weight_n"] == pytest.approx(0.01 * M * G)
    assert f["gain_error_equivalent"] == pytest.approx(0.01)
    assert "+1 % of m g" in f["text"] and "cannot tell these apart" in f["text"]


@pytest.mark.parametrize(
    "dm_x, dm_y, f0",
    [
        (0.28, 0.28, None),  # no z constant force found
        (0.28, -0.27, -2.7),  # x and y disagree in sign: not one payload
        (0.28, 0.10, -2.7),  # a mass error on one axis mostly: an inertia or scaling error
    ],
)
def test_no_payload_check_without_an_agreeing_payload_and_a_z_force(dm_x, dm_y, f0):
    assert payload_weight_finding(_findings(dm_x, dm_y, f0), M, G) is None


def test_no_mass_error_on_y_means_no_check():
    findings = [f for f in _findings(0.28, 0.28, -2.7) if f["axis"] != "y"]
    assert payload_weight_finding(findings, M, G) is None


def test_the_gain_error_reading_gives_its_size_or_its_bound():
    from napas_gpt.gap.payload import gain_error_reading

    beyond = payload_weight_finding(_findings(0.282, 0.282, -0.282 * G + 0.01 * M * G), M, G)
    assert gain_error_reading(beyond).startswith(
        "beyond the payload's weight the z constant force is +0.922 N: a z force-constant "
        "error of +1 % of m g"
    )
    weight = payload_weight_finding(_findings(0.284, 0.280, -2.71), M, G)
    # tolerance: 10 % of the 2.77 N weight = 0.277 N, 0.30 % of m g = 92.2 N
    assert "within +-0.3 % of m g" in gain_error_reading(weight)
