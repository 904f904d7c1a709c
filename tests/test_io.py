"""napas_gpt.io: atomic artifact writes (the old file survives a failed write, no temporary
is left behind) and plain-JSON conversion."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from napas_gpt.errors import NapasError
from napas_gpt.io import atomic_path, atomic_write_json, first_line, json_safe


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "metrics.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("crash mid-write")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_a_new_file_gets_the_umask_mode_and_a_replaced_one_keeps_its_own(tmp_path):
    """mkstemp makes 0o600 files; an artifact gets the mode any other tool's file would."""
    old = os.umask(0o027)
    try:
        new = atomic_write_json(tmp_path / "new.json", {})
        assert new.stat().st_mode & 0o777 == 0o640
        kept = tmp_path / "kept.json"
        kept.write_text("{}")
        kept.chmod(0o604)
        atomic_write_json(kept, {"a": 1})
        assert kept.stat().st_mode & 0o777 == 0o604
    finally:
        os.umask(old)


@pytest.mark.parametrize("case", ["folder", "file_as_folder"])
def test_a_target_that_cannot_be_a_file_is_one_line(tmp_path, case):
    if case == "folder":
        target, expect = tmp_path / "out.npz", "is a folder, not a file"
        target.mkdir()
    else:
        (tmp_path / "afile").write_text("x")
        target, expect = tmp_path / "afile" / "out.npz", "is a file, not a folder"
    with pytest.raises(NapasError) as err, atomic_path(target) as tmp:
        tmp.write_text("x")
    msg = str(err.value)
    assert msg.startswith(f"{target}: ") and expect in msg and "\n" not in msg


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
