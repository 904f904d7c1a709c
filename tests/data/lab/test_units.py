"""napas_gpt.data.lab.units: unit strings and the column factors to SI."""

from __future__ import annotations

import math

import pytest

from napas_gpt.data.lab.units import column_factors, parse_unit
from napas_gpt.errors import NapasError


def test_units():
    assert parse_unit("mm", "u") == ("length", 1e-3)
    assert parse_unit(" µm ", "u") == ("length", 1e-6)
    assert parse_unit("[urad]", "u") == ("angle", 1e-6)
    assert parse_unit("mN·m", "u") == ("torque", 1e-3)
    assert parse_unit("Nm", "u")[0] == "torque" and parse_unit("nm", "u")[0] == "length"
    assert parse_unit("deg", "u") == ("angle", math.pi / 180)
    assert parse_unit("SI", "u") == (None, 1.0)
    pose = ["length"] * 3 + ["angle"] * 3
    assert column_factors(["mm", "mrad"], pose, "q") == [1e-3] * 6
    assert column_factors(["mrad", "um"], pose, "q") == [1e-6] * 3 + [1e-3] * 3
    assert column_factors(None, pose, "q") == [1.0] * 6
    assert column_factors("ms", ["time"], "t") == [1e-3]
    with pytest.raises(NapasError, match="two units for the length columns"):
        column_factors(["mm", "um"], pose, "q")
    with pytest.raises(NapasError, match="unit 's' is a time, but the columns are length"):
        column_factors("s", ["length"], "fz")
