"""napas_gpt.sim.reference: a 6-DOF reference from an x-y path or a standstill, its 24
signals, and its checks (shape, finiteness, uniform sampling, stage range) as one line."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from napas_gpt.errors import NapasError
from napas_gpt.sim.reference import Reference, as_reference
from napas_gpt.sim.trajectory import xy_path

TS = 1.0 / 2000.0


@pytest.fixture(scope="module")
def path():
    return xy_path([[0.02, 0.02], [0.06, 0.03]], 0.03, 0.5, 10.0, 500.0, TS, dwell=0.05)


def test_a_path_becomes_x_y_with_z_and_rotations_held(path):
    ref = as_reference(path, z=1e-4, where="sim")
    assert np.array_equal(ref.pos[:, :2], path.pos) and np.array_equal(ref.acc[:, :2], path.acc)
    assert (
        np.all(ref.pos[:, 2] == 1e-4) and not np.any(ref.vel[:, 2:]) and not np.any(ref.acc[:, 2:])
    )
    assert np.array_equal(ref.constant_velocity, path.constant_velocity) and len(ref) == len(path)
    sig = ref.signals()
    assert sig.shape == (len(ref), 24)
    assert np.array_equal(sig[:, 18:20], path.jerk)  # [pos, vel, acc, jerk]
    ref.validate("sim")
    assert as_reference(ref, z=0.0, where="sim") is ref


def test_a_batch_of_standstills_and_the_jerk_it_derives(path):
    ref = Reference.constant(
        np.array([[0.05, 0.05, 0, 0, 0, 0], [0.02, 0.08, 0, 0, 0, 0]]), 0.01, TS
    )
    assert ref.pos.shape == (2, 21, 6) and not ref.constant_velocity.any()
    ref.validate("sim")
    no_jerk = dataclasses.replace(as_reference(path, 0.0, "sim"), jerk=None)
    assert np.allclose(no_jerk.signals()[:, 18], np.gradient(path.acc[:, 0], TS))


def test_a_levitation_offset_of_millimetres_is_accepted(path):
    as_reference(path, -0.002, "sim").validate("sim")


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda r: {"pos": r.pos[:, :5]}, "reference pos must be"),
        (lambda r: {"acc": np.where(np.arange(6) == 0, np.nan, r.acc)}, "acc has non-finite"),
        (lambda r: {"t": r.t * 1.5}, "not uniformly sampled"),
        (lambda r: {"pos": r.pos + np.r_[0.2, 0, 0, 0, 0, 0]}, "leaves the stage range"),
        (lambda r: {"ts": 0.0}, "ts must be > 0"),
        # 0.5 mm of levitation offset written as 0.5 (mm read as m)
        (lambda r: {"pos": r.pos + np.r_[0, 0, 0.5, 0, 0, 0]}, "reference z reaches 0.5 m"),
    ],
)
def test_bad_references_are_one_line(path, change, match):
    ref = as_reference(path, 0.0, "sim")
    with pytest.raises(NapasError, match="^sim.trajectory: reference .*" + match.split(" ", 1)[-1]):
        dataclasses.replace(ref, **change(ref)).validate("sim.trajectory")
    with pytest.raises(NapasError, match="must be a Trajectory or Reference, got list"):
        as_reference([], 0.0, "sim")
