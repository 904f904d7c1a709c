"""napas_gpt.data.lab.tree: the node types the readers produce. A LazyArray is read only when
materialized (never for its shape or kind), and ``is_numeric`` accepts exactly the array kinds a
signal can be loaded from."""

from __future__ import annotations

import numpy as np
import pytest

from napas_gpt.data.lab.tree import LazyArray, ObjectNode, is_numeric, materialize, shape_of


def _counting(data: np.ndarray) -> tuple[LazyArray, list[int]]:
    calls: list[int] = []

    def loader() -> np.ndarray:
        calls.append(1)
        return data

    return LazyArray(data.shape[::-1], loader), calls  # a shape the data lacks: told, not read


def test_lazy_array_is_read_only_when_materialized():
    """shape_of and is_numeric answer from the node (a v7.3 file's array may not fit in memory);
    materialize returns the loader's own array, read once per call."""
    data = np.arange(6.0).reshape(2, 3)
    lazy, calls = _counting(data)
    assert shape_of(lazy) == (3, 2)  # the node's shape, not the data's
    assert is_numeric(lazy)
    assert calls == []
    assert materialize(lazy) is data
    assert lazy.load() is data
    assert len(calls) == 2


@pytest.mark.parametrize(
    "node",
    [np.ones((2, 1)), {"a": 1}, [np.ones(1)], "text", ObjectNode("timeseries"), None, 3.0],
    ids=["array", "struct", "list", "char", "object", "none", "scalar"],
)
def test_materialize_returns_other_nodes_themselves(node):
    """Only a LazyArray is loaded; every other node comes back as the very same object."""
    assert materialize(node) is node


@pytest.mark.parametrize(
    "node", [np.zeros((4, 1)), np.zeros((2, 3, 5)), np.zeros(7), [1.0, 2.0], 2.5, "abc"]
)
def test_shape_of_plain_nodes_is_numpys(node):
    """Non-lazy nodes have numpy's shape (MATLAB's own, as the readers keep it)."""
    assert shape_of(node) == np.shape(node)


@pytest.mark.parametrize(
    ("node", "numeric"),
    [
        (np.zeros(2, dtype=bool), True),
        (np.zeros(2, dtype=np.int8), True),
        (np.zeros(2, dtype=np.uint16), True),
        (np.zeros(2, dtype=np.float32), True),
        (np.zeros(2, dtype=np.complex128), True),
        (np.zeros(2, dtype=[("real", "f8"), ("imag", "f8")]), False),  # a struct record
        (np.empty(2, dtype=object), False),  # a cell
        (np.array(["ab"]), False),
        (np.array([b"ab"]), False),
        (np.zeros(2, dtype="datetime64[s]"), False),
        (np.zeros(2, dtype="timedelta64[s]"), False),
        (1.0, False),  # not an array node
        ([1.0, 2.0], False),
        ("1.0", False),
        (ObjectNode("double"), False),
    ],
)
def test_is_numeric_kinds(node, numeric):
    """Numbers (bool, int, uint, float, complex) are numeric; records, objects, text, times and
    non-array nodes are not."""
    assert is_numeric(node) is numeric


def test_object_node_keeps_its_class():
    """An ObjectNode is compared by its MATLAB class (the readers' tests compare trees)."""
    assert ObjectNode("timeseries") == ObjectNode("timeseries")
    assert ObjectNode("timeseries") != ObjectNode("sparse")
    assert ObjectNode("Simulink.SimulationData.Dataset").classname == (
        "Simulink.SimulationData.Dataset"
    )
