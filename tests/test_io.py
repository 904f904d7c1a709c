"""napas_gpt.io: atomic artifact writes (the old file survives a failed write, no temporary
is left behind) and plain-JSON conversion."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from napas_gpt.io import atomic_path, atomic_write_json, first_line, json_safe


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "metrics.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash mid-write")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_json_of_numpy_values_and_paths(tmp_path):
    path = atomic_write_json(
        tmp_path / "sub" / "a.json", {"x": np.arange(3), "y": np.float64(2.5), "p": tmp_path}
    )
    assert json.loads(path.read_text()) == {"x": [0, 1, 2], "y": 2.5, "p": str(tmp_path)}


def test_json_safe_maps_non_finite_to_none_and_objects_to_text():
    out = json_safe({1: [math.nan, np.float64(math.inf), np.int64(3)], "o": object})
    assert out["1"][:2] == [None, None] and out["1"][2] == 3 and isinstance(out["o"], str)
    assert json.dumps(out)


def test_first_line_of_an_error():
    assert first_line(ValueError("bad value\nmore detail")) == "ValueError: bad value"
