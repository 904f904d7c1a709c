"""Section 6b's comparison of the preset's loop effects with the diagnosis
(napas_gpt.validation_report)."""

from napas_gpt.validation_report import _preset_table


class _Report:
    ranking = [
        {
            "effect": "sensor_periodic_error",
            "significant": True,
            "z_score": 93.5,
            "params": {"amplitude_1_z_from_y": 1.002e-8, "amplitude_1_z_from_x": 1e-11},
            "per_axis_explained_pct": {"x": 1e-12, "z": 0.0616},
        },
        {"effect": "force_crosstalk", "significant": False, "z_score": -20.0},
    ]
    details = {
        "per_axis": {"x": {"effects": ["eddy_damping"]}, "z": {"effects": []}},
        "detection_limits": {
            "eddy_damping": {"x": {"force_rms_limit": 1e-5}},
            "force_crosstalk": {"z": {"force_rms_limit": 6e-4}},
            "actuator_delay": {"z": {"force_rms_limit": 1e-4}},
        },
        "confusion_pairs": [{"a": "actuator_delay", "b": "gain_error", "correlation": 0.97}],
    }


def test_each_preset_effect_gets_the_diagnosis_verdict():
    truth = {
        "eddy_damping": {"force_rms": {"x": 2e-3}},
        "force_crosstalk": {"force_rms": {"z": 2e-4}},
        "actuator_delay": {"force_rms": {"z": 5e-4}},
        "sensor_periodic_error": {"measurement_amplitude": 1e-8},
    }
    rows = {
        line.split("|")[1].strip(): line.split("|")[4].strip()
        for line in _preset_table(truth, _Report).splitlines()
        if line.startswith("| `")
    }
    assert rows["`eddy_damping`"] == "named on x"
    assert rows["`force_crosstalk`"] == "not named: below its detection limit on z"
    assert rows["`actuator_delay`"] == (
        "not named, though above its detection limit (see the ranking); "
        "not told apart from `gain_error`"
    )
    assert rows["`sensor_periodic_error`"] == (
        "not named; significant in the ranking (z = 94, fitted amplitude_1_z_from_y = 1e-08 m) "
        "but it explains only 0.062 % of the held-out gap on z, too little to be named beside "
        "the rest"
    )


def test_a_sensor_error_above_nyquist_is_placed_against_the_sample_rate():
    """A periodic sensor error that the path's speed puts above the Nyquist frequency: the
    row says at what frequency and for how much of the motion (why it is hard to see)."""
    truth = {
        "sensor_periodic_error": {
            "measurement_amplitude": 1e-8,
            "error_frequency_hz": 7270.0,
            "above_nyquist_share": 0.97,
            "nyquist_hz": 1000.0,
        }
    }
    row = next(ln for ln in _preset_table(truth, _Report).splitlines() if ln.startswith("| `"))
    assert (
        row.split("|")[4]
        .strip()
        .startswith(
            "not named; at the path's speed it runs at 7.3e+03 Hz, above the 1000 Hz Nyquist "
            "frequency for 97 % of the moving time: sampled, it aliases to a wideband error; "
            "significant in the ranking (z = 94"
        )
    )
