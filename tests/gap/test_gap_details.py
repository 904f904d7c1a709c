"""Report details: what the attribution's outcome is turned into for the report."""

from __future__ import annotations

from types import SimpleNamespace

from napas_gpt.gap.details import _alternatives, _mark_confounded
from napas_gpt.gap.ranking import RankRow


def _row(effect: str, pooled: float, per_axis: dict[str, float]) -> RankRow:
    return RankRow(effect, "dynamic", pooled, pooled, pooled, 50.0, True, {}, per_axis)


def test_alternatives_are_compared_on_the_axes_where_the_effect_is_named():
    """A drift on z explains as much of the pooled gap as a drag named on x, but nothing on
    x: it is no alternative to the drag. A term as good on x is."""
    drag = _row("eddy_damping", 10.0, {"x": 97.0, "z": 0.1})
    drift = _row("drift", 8.0, {"x": 0.5, "z": 9.0})
    lag = _row("actuator_delay", 7.0, {"x": 90.0})
    verdicts = SimpleNamespace(
        per_axis={"x": SimpleNamespace(effects=["eddy_damping"]), "z": SimpleNamespace(effects=[])}
    )
    result = SimpleNamespace(
        selected=[SimpleNamespace(name="eddy_damping")],
        ranking=[drag, drift, lag],
        verdicts=verdicts,
    )
    alt = _alternatives(result)
    assert [a["effect"] for a in alt] == ["actuator_delay"]
    assert alt[0]["axis"] == "x" and alt[0]["first_explained_pct"] == 97.0


def test_candidates_the_per_log_map_absorbs_are_marked_on_its_axes_only():
    limits = {
        "gain_error": {"z": {"force_rms_limit": 0.001, "observable": True}},
        "eddy_damping": {
            "x": {"force_rms_limit": 1e-5, "observable": True},
            "z": {"force_rms_limit": 0.001, "observable": True},
        },
    }
    pairs = [
        {"a": "offset", "b": "drift", "correlation": 0.95},  # an ordinary pair: not marked
        {"a": "gain_error", "b": "static_map_per_log+offset", "correlation": 1.0, "nuisance": True},
        {
            "a": "eddy_damping",
            "b": "static_map_per_log+offset",
            "correlation": 0.9,
            "nuisance": True,
        },
    ]
    out = _mark_confounded(limits, pairs, ["z"])
    assert out == {"z": ["gain_error", "eddy_damping"]}
    assert limits["gain_error"]["z"]["confounded_with"] == "static_map_per_log+offset"
    assert "confounded_with" not in limits["eddy_damping"]["x"]  # x has no per-log map
