"""Tests of napas_gpt.export.compensation_table: the bilinear lookup table on its own.

The table's path through a full compensation spec (its errors named there, the fast module
and the C source) is tested in ``test_compensation.py``; here the literal evaluator
:func:`table_value` against scipy's ``RegularGridInterpolator`` on the same nodes, the
edge and domain rules of the module docstring, validation of single tables and the flat
layout the C source reads.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.interpolate import RegularGridInterpolator

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.errors import NapasError
from napas_gpt.export.compensation import REF_SIGNALS
from napas_gpt.export.compensation_table import (
    UNSUPPORTED_WEIGHT,
    CompensationTable,
    check_table,
    flat_tables,
    spec_entry,
    table_value,
)

DT = torch.float64


def make_table(n1: int = 6, n2: int = 4, *, seed: int = 0, holes: bool = True, **kw):
    """A validated random table over (pos_x, pos_y), with unsupported nodes if ``holes``."""
    rng = np.random.default_rng(seed)
    supported = rng.uniform(size=(n1, n2)) > 0.25 if holes else None
    args = dict(
        axis="z",
        signals=("pos_x", "pos_y"),
        origin=[-0.031, 0.012],
        step=[0.013, 0.007],
        values=rng.normal(size=(n1, n2)),
        supported=supported,
        effect="static_map",
    )
    args.update(kw)
    return check_table(0, CompensationTable(**args), REF_SIGNALS)


def nodes(table: CompensationTable) -> tuple[np.ndarray, np.ndarray]:
    n1, n2 = table.shape
    return (
        table.origin[0] + table.step[0] * np.arange(n1),
        table.origin[1] + table.step[1] * np.arange(n2),
    )


def evaluate(table: CompensationTable, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    value, bad = table_value(
        table, torch.tensor(s[:, 0], dtype=DT), torch.tensor(s[:, 1], dtype=DT)
    )
    assert value.dtype == DT and bad.dtype == torch.bool
    return value.numpy(), bad.numpy()


def scipy_oracle(table: CompensationTable, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Value and flag from scipy's linear interpolation at ``s`` clipped to the grid (the
    documented edge rule); the flag interpolates the unsupported-node indicator, whose
    bilinear value is the share of the sample's value that comes from unsupported nodes."""
    x1, x2 = nodes(table)
    clipped = np.column_stack([np.clip(s[:, 0], x1[0], x1[-1]), np.clip(s[:, 1], x2[0], x2[-1])])
    value = RegularGridInterpolator((x1, x2), table.values, method="linear")(clipped)
    share = RegularGridInterpolator((x1, x2), (~table.supported).astype(float), method="linear")
    return value, share(clipped) > UNSUPPORTED_WEIGHT


# ---------------------------------------------------------------------- the evaluator
def test_inside_the_grid_it_is_scipy_bilinear_interpolation():
    """Random in-grid samples: value and unsupported flag equal scipy's on the same nodes."""
    table = make_table()
    x1, x2 = nodes(table)
    rng = np.random.default_rng(1)
    s = np.column_stack([rng.uniform(x1[0], x1[-1], 500), rng.uniform(x2[0], x2[-1], 500)])
    value, bad = evaluate(table, s)
    value_ref, bad_ref = scipy_oracle(table, s)
    np.testing.assert_allclose(value, value_ref, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(bad, bad_ref)
    assert 0.1 < bad.mean() < 0.9  # both outcomes exercised


def test_outside_the_grid_the_edge_value_holds():
    """Samples beyond every edge and corner equal scipy at the sample clipped to the grid
    (not scipy's linear extrapolation, which differs there)."""
    table = make_table(seed=2)
    x1, x2 = nodes(table)
    rng = np.random.default_rng(3)
    span1, span2 = x1[-1] - x1[0], x2[-1] - x2[0]
    s = np.column_stack(
        [
            rng.uniform(x1[0] - 2 * span1, x1[-1] + 2 * span1, 400),
            rng.uniform(x2[0] - 2 * span2, x2[-1] + 2 * span2, 400),
        ]
    )
    outside = (s[:, 0] < x1[0]) | (s[:, 0] > x1[-1]) | (s[:, 1] < x2[0]) | (s[:, 1] > x2[-1])
    assert outside.sum() > 200
    value, bad = evaluate(table, s)
    value_ref, bad_ref = scipy_oracle(table, s)
    np.testing.assert_allclose(value, value_ref, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(bad, bad_ref)
    extrapolated = RegularGridInterpolator(
        (x1, x2), table.values, method="linear", bounds_error=False, fill_value=None
    )(s)
    assert np.max(np.abs(value[outside] - extrapolated[outside])) > 0.1


def test_a_bilinear_function_is_reproduced_exactly():
    """``a + b s1 + c s2 + d s1 s2`` sampled on the nodes is returned exactly anywhere in
    the grid, including on nodes and on the last row and column (f = 1 there)."""
    a, b, c, d = 0.7, -3.0, 11.0, 250.0
    table = make_table(5, 7, seed=4, holes=False)
    x1, x2 = nodes(table)
    table.values = a + b * x1[:, None] + c * x2[None, :] + d * x1[:, None] * x2[None, :]
    rng = np.random.default_rng(5)
    s = np.column_stack([rng.uniform(x1[0], x1[-1], 300), rng.uniform(x2[0], x2[-1], 300)])
    grid = np.stack(np.meshgrid(x1, x2, indexing="ij"), -1).reshape(-1, 2)
    s = np.concatenate([s, grid])
    value, bad = evaluate(table, s)
    expected = a + b * s[:, 0] + c * s[:, 1] + d * s[:, 0] * s[:, 1]
    np.testing.assert_allclose(value, expected, rtol=0, atol=1e-12)
    assert not bad.any()


def test_node_values_are_returned_at_the_nodes():
    """At node (i, j) the table is V[i, j], also when that node is unsupported."""
    table = make_table(seed=6)
    x1, x2 = nodes(table)
    i, j = np.meshgrid(np.arange(len(x1)), np.arange(len(x2)), indexing="ij")
    s = np.column_stack([x1[i.ravel()], x2[j.ravel()]])
    value, bad = evaluate(table, s)
    np.testing.assert_allclose(value, table.values.ravel(), rtol=0, atol=1e-14)
    np.testing.assert_array_equal(bad, ~table.supported.ravel())


def test_unsupported_share_must_exceed_the_threshold():
    """One unsupported corner of a unit cell: weight ``f1 f2`` exactly 0.01 is still in the
    domain ("more than"), a hair above it is not; the other corners never flag."""
    supported = np.ones((2, 2), bool)
    supported[1, 1] = False
    table = make_table(
        2, 2, origin=[0.0, 0.0], step=[1.0, 1.0], values=np.zeros((2, 2)), supported=supported
    )
    assert UNSUPPORTED_WEIGHT == 0.01
    s = np.array([[0.5, 0.02], [0.5, 0.0201], [0.98, 0.0], [0.0, 0.98], [0.011, 0.999]])
    _, bad = evaluate(table, s)
    assert bad.tolist() == [False, True, False, False, True]


def test_supported_defaults_to_all_nodes():
    """No ``supported`` given: every node has data, so no sample (in or beyond the grid)
    is flagged."""
    table = make_table(holes=False)
    assert table.supported.dtype == bool and table.supported.all()
    rng = np.random.default_rng(7)
    s = np.column_stack([rng.uniform(-1, 1, 100), rng.uniform(-1, 1, 100)])
    assert not evaluate(table, s)[1].any()


@pytest.mark.parametrize(
    "bad",
    [np.nan, np.inf, -np.inf],
)
def test_non_finite_inputs_give_nan(bad):
    """The docstring: "Non-finite inputs give NaN (the caller zeroes such rows)"."""
    table = make_table(seed=8)
    value, unsupported = evaluate(table, np.array([[bad, 0.02], [0.0, 0.02]]))
    assert np.isnan(value[0]) and np.isfinite(value[1])
    assert unsupported[0]


# ---------------------------------------------------------------------- validation
def test_check_table_returns_a_float64_copy():
    """Lists are converted to float64 arrays, the result owns its arrays (editing the
    input afterwards changes nothing) and a dict gives the same table."""
    values = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
    raw = CompensationTable("rx", ["vel_x", "acc_y"], [0, -1], [1, 2], values, [[1, 1, 0]] * 2)
    table = check_table(3, raw, REF_SIGNALS)
    assert table.signals == ("vel_x", "acc_y") and table.shape == (2, 3)
    assert table.origin.dtype == table.step.dtype == table.values.dtype == np.float64
    assert table.supported.dtype == bool and table.supported[:, 2].tolist() == [False, False]
    values[0][0] = 99.0
    assert table.values[0, 0] == 1.0
    again = check_table(3, json.loads(json.dumps(table.to_dict())), REF_SIGNALS)
    for name in ("origin", "step", "values", "supported"):
        np.testing.assert_array_equal(getattr(again, name), getattr(table, name))
    assert (again.axis, again.signals, again.effect) == (table.axis, table.signals, table.effect)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"origin": [0.0, 0.0, 0.0]}, "origin and step must have 2 entries each"),
        ({"step": [[0.1, 0.1]]}, r"step must have 1 dimension\(s\), got shape \(1, 2\)"),
        ({"step": [0.1, -0.2]}, r"step must be > 0, got \[0.1, -0.2\]"),
        ({"values": [1.0, 2.0, 3.0]}, "values must have 2 dimension"),
        ({"values": [["a", "b"], ["c", "d"]]}, "values is not numeric"),
        ({"origin": [0.0, np.inf]}, "origin has a non-finite value"),
        ({"supported": np.ones((2, 2))}, r"supported must be a \(2, 2\) bool array"),
        ({"signals": ("pos_x", "pos_y", "pos_z")}, "two different names"),
        ({"signals": ("pos_x", "speed_y")}, "signal 'speed_y' is not a reference signal"),
        ({"axis": "fz"}, "axis 'fz' is not one of"),
    ],
)
def test_bad_table_is_one_line_naming_table_and_field(change, message):
    args = dict(
        axis="z", signals=("pos_x", "pos_y"), origin=[0.0, 0.0], step=[0.1, 0.1],
        values=np.zeros((2, 2)), effect="ripple",
    )  # fmt: skip
    args.update(change)
    with pytest.raises(NapasError, match=message) as info:
        check_table(5, CompensationTable(**args), REF_SIGNALS)
    text = str(info.value)
    assert text.startswith("compensation table 5 (ripple): ") and "\n" not in text


def test_a_signal_must_be_in_the_given_reference():
    """The reference signal names are an argument, not a global."""
    table = CompensationTable("z", ("pos_x", "pos_y"), [0, 0], [1, 1], np.zeros((2, 2)))
    with pytest.raises(NapasError, match="signal 'pos_y' is not a reference signal"):
        check_table(0, table, ("pos_x", "vel_x"))
    assert check_table(0, table, ("pos_y", "pos_x")).signals == ("pos_x", "pos_y")


def test_spec_entry_dict_and_type_errors():
    """Unknown keys, missing fields and other types are one-line errors naming ``where``;
    ``where`` gains the effect (or "no effect")."""
    fields = {"axis", "signals", "origin", "step", "values", "supported", "effect", "note"}
    good = dict(axis="y", signals=("pos_x", "pos_y"), origin=[0, 0], step=[1, 1], values=[[0]])
    entry, where = spec_entry(dict(good), CompensationTable, fields, "table 2")
    assert isinstance(entry, CompensationTable) and where == "table 2 (no effect)"
    _, where = spec_entry(dict(good, effect="e1"), CompensationTable, fields, "table 2")
    assert where == "table 2 (e1)"
    cases = [
        (dict(good, colour=1), r"table 2: unknown fields \['colour'\]"),
        ({"axis": "y"}, "table 2: .*missing"),
        ([1, 2], "table 2: expected a CompensationTable or dict, got list"),
        (dict(good, axis="w"), r"table 2 \(no effect\): axis 'w' is not one of"),
    ]
    for entry, message in cases:
        with pytest.raises(NapasError, match=message) as info:
            spec_entry(entry, CompensationTable, fields, "table 2")
        assert "\n" not in str(info.value)


def test_label_names_axis_signals_size_and_range():
    table = make_table(6, 4, seed=9)
    table.values[2, 1] = -7.25
    label = table.label()
    assert label.startswith("static_map: z += table(pos_x, pos_y) 6 x 4 nodes")
    assert "step 0.013 x 0.007" in label and label.endswith("|value| <= 7.25")


# ---------------------------------------------------------------------- flat layout
def test_flat_tables_address_every_node_row_major():
    """``values[offset[t] + i * size[t, 1] + j] == V_t[i, j]`` (and the same for
    ``supported``): the addressing the C source uses; indices of axis and signals."""
    tables = [
        make_table(3, 5, seed=10),
        make_table(4, 2, seed=11, axis="rx", signals=("acc_y", "vel_x"), origin=[1.0, -2.0]),
        make_table(2, 2, seed=12, axis="x", signals=("jerk_rz", "pos_z")),
    ]
    flat = flat_tables(tables, REF_SIGNALS)
    assert flat["offset"].tolist() == [0, 15, 23] and flat["values"].shape == (27,)
    assert flat["size"].tolist() == [[3, 5], [4, 2], [2, 2]]
    assert flat["axis"].tolist() == [AXIS_NAMES.index(a) for a in ("z", "rx", "x")]
    assert flat["signal"][1].tolist() == [REF_SIGNALS.index("acc_y"), REF_SIGNALS.index("vel_x")]
    assert flat["signal"][2].tolist() == [REF_SIGNALS.index("jerk_rz"), REF_SIGNALS.index("pos_z")]
    for t, table in enumerate(tables):
        np.testing.assert_array_equal(flat["origin"][t], table.origin)
        np.testing.assert_array_equal(flat["step"][t], table.step)
        n1, n2 = table.shape
        for i in range(n1):
            for j in range(n2):
                k = flat["offset"][t] + i * flat["size"][t, 1] + j
                assert flat["values"][k] == table.values[i, j]
                assert flat["supported"][k] == table.supported[i, j]
    for name in ("axis", "signal", "size", "offset"):
        assert flat[name].dtype == np.int64, name


def test_flat_tables_without_tables_pad_with_one_zero():
    flat = flat_tables([], REF_SIGNALS)
    assert flat["values"].tolist() == [0.0] and flat["supported"].tolist() == [False]
    for name in ("signal", "origin", "step", "size"):
        assert flat[name].shape == (0, 2), name
    assert flat["axis"].shape == flat["offset"].shape == (0,)
