"""napas_gpt.export.meta: the meta.json of every artifact, written and read back, and the
one-line refusal of a foreign, newer or re-ordered predictor."""

from __future__ import annotations

import json

import pytest
from spec_helpers import make_spec

from napas_gpt.data.dataset import INPUT_NAMES, INPUT_UNITS
from napas_gpt.errors import NapasError
from napas_gpt.export.meta import META_FORMAT_VERSION, export_meta, parse_meta


@pytest.fixture(scope="module")
def meta():
    return export_meta(make_spec("linear_rbf_periodic", m=12, variance=True, seed=3), "c")


def test_meta_round_trips_through_json(meta):
    back = parse_meta(json.dumps(meta), "p/meta.json")
    assert back == json.loads(json.dumps(meta))
    assert back["input_names"] == list(INPUT_NAMES) and back["input_units"] == list(INPUT_UNITS)
    assert back["artifact"] == "c" and back["has_variance"] is True
    assert len(back["domain_low"]) == len(INPUT_NAMES) and "has_compensation" not in back


@pytest.mark.parametrize(
    "change, match",
    [
        ({"format": "other.tool"}, "p/meta.json: meta.json format is 'other.tool'"),
        ({"format_version": META_FORMAT_VERSION + 1}, "incompatible format_version"),
        ({"input_names": list(reversed(INPUT_NAMES))}, "input layout"),
        ({"input_units": ["mm"] * len(INPUT_NAMES)}, "input units"),
    ],
)
def test_a_foreign_or_incompatible_meta_is_refused_in_one_line(meta, change, match):
    with pytest.raises(NapasError, match=match):
        parse_meta(json.dumps({**meta, **change}), "p/meta.json")


def test_unreadable_meta_is_one_line():
    with pytest.raises(NapasError, match="not valid JSON"):
        parse_meta(b"\xff{", "p/meta.json")
    with pytest.raises(NapasError, match="not a JSON object"):
        parse_meta("[1, 2]", "p/meta.json")
