"""napas_gpt.gap.verdict: the per-axis verdict rules on hand-made test-part contributions,
and the identification rule for named effects."""

from __future__ import annotations

import numpy as np

from napas_gpt.gap.candidates import EddyDamping, GainError
from napas_gpt.gap.config import SignificanceSection
from napas_gpt.gap.fit import PartStats
from napas_gpt.gap.generic_candidates import Offset
from napas_gpt.gap.terms import FittedCandidate
from napas_gpt.gap.verdict import Contributions, axis_verdicts, unidentified_effects


def _stats(excess_z: float = 100.0) -> PartStats:
    """Test-part stats: unit noise per axis, a gap of ``excess_z`` noise stds on z only."""
    noise = np.full(6, 1000.0)
    std = np.full(6, 10.0)
    ss = noise.copy()
    ss[2] += excess_z * 10.0
    return PartStats(ss=ss, noise=noise, noise_std=std)


def _contrib(rows: list[tuple[str, str, int, float]]) -> Contributions:
    """Contributions from ``(name, kind, axis, gain)`` rows (z = gain / 2, noise var 1)."""
    gain = np.zeros((len(rows), 6))
    for i, (_, _, a, g) in enumerate(rows):
        gain[i, a] = g
    return Contributions(
        names=[r[0] for r in rows],
        kinds=[r[1] for r in rows],
        gain=gain,
        z=gain / 2.0,
        ssr_final=np.zeros(6),
    )


def _verdicts(contrib: Contributions, stats: PartStats, unidentified=(), off_axes=None):
    sig = SignificanceSection()
    rules = ("z_critical", "gap_excess_min", "min_axis_share", "min_explained")
    return axis_verdicts(
        contrib,
        stats,
        **{name: getattr(sig, name) for name in rules},
        unidentified=unidentified,
        off_axes=off_axes,
    )


def test_verdict_none_without_gap_or_terms():
    v = _verdicts(_contrib([]), _stats(0.0))
    assert v.top_effect == "none" and not v.selected
    assert all(a.verdict == "none" for a in v.per_axis.values())


def test_verdict_unexplained_gap_and_generic_only():
    # Nothing selected on a clear z gap; then only a generic term explaining it.
    assert _verdicts(_contrib([]), _stats()).per_axis["z"].verdict == "unexplained"
    v = _verdicts(_contrib([("static_map", "generic", 2, 900.0)]), _stats())
    assert v.top_effect == "unexplained" and not v.selected
    assert v.per_axis["z"].verdict == "unexplained" and v.per_axis["z"].generic == ["static_map"]


def test_verdict_names_effects_per_axis_beside_generic_terms():
    rows = [
        ("static_map", "generic", 2, 700.0),
        ("force_crosstalk", "dynamic", 2, 250.0),
        ("eddy_damping", "dynamic", 0, 300.0),
    ]
    stats = _stats()
    stats.ss[0] += 300.0
    v = _verdicts(_contrib(rows), stats)
    assert v.per_axis["z"].verdict == "effect" and v.per_axis["z"].effects == ["force_crosstalk"]
    assert v.per_axis["x"].effects == ["eddy_damping"]
    assert v.selected == ["force_crosstalk", "eddy_damping"]  # order of selection
    assert v.top_effect == "eddy_damping"  # the largest contribution


def test_verdict_small_share_is_partial_not_named():
    # 5 % of the z gap: the axis is below min_explained (50 %), the effect is partial.
    v = _verdicts(_contrib([("gain_error", "dynamic", 2, 50.0)]), _stats())
    assert v.per_axis["z"].verdict == "unexplained" and v.partial == ["gain_error"]
    assert v.top_effect == "unexplained"


def test_effect_with_no_parameter_off_zero_is_unidentified():
    """Named only if some linear parameter is >= 2 standard errors from 0; generic terms
    and terms without errors are not judged."""

    def fitted(cand, theta, std):
        return FittedCandidate(cand, np.array(theta), {}, None if std is None else np.array(std))

    eddy = EddyDamping(axes=("x",), lift=False, cubic=())
    assert unidentified_effects([fitted(eddy, [3.0], [2.0])]) == ["eddy_damping"]
    assert unidentified_effects([fitted(eddy, [-4.1], [2.0])]) == []
    assert unidentified_effects([fitted(GainError(), [0.01], None)]) == []
    assert unidentified_effects([fitted(Offset(axes=("z",)), [0.1], [1.0])]) == []
    # A column held at 0 (infinite error) does not count either way.
    two = EddyDamping(axes=("x", "y"), lift=False, cubic=())
    assert unidentified_effects([fitted(two, [0.0, 5.0], [np.inf, 1.0])]) == []
    assert unidentified_effects([fitted(two, [0.0, 1.0], [np.inf, 1.0])]) == ["eddy_damping"]
    # Applied in the verdict: an unidentified effect is partial, not named.
    contrib = _contrib([("eddy_damping", "dynamic", 2, 800.0)])
    named = _verdicts(contrib, _stats())
    demoted = _verdicts(contrib, _stats(), unidentified=["eddy_damping"])
    assert named.selected == ["eddy_damping"]
    assert demoted.selected == [] and demoted.partial == ["eddy_damping"]


def test_an_effect_taken_off_an_axis_is_not_named_there():
    # The re-simulation's rule (off_axes): named on x, taken off z, where the gap stays.
    rows = [("eddy_damping", "dynamic", 0, 300.0), ("eddy_damping_z", "dynamic", 2, 800.0)]
    stats = _stats()
    stats.ss[0] += 300.0
    v = _verdicts(_contrib(rows), stats, off_axes={"eddy_damping_z": ["z"]})
    assert v.per_axis["x"].effects == ["eddy_damping"]
    assert v.per_axis["z"].verdict == "unexplained" and v.per_axis["z"].effects == []
    assert v.partial == ["eddy_damping_z"]


def test_a_significant_effect_below_its_axis_share_is_not_named():
    # Selected first, z = 100 against the noise, but 4 % of the z gap: below min_axis_share
    # (5 %); a generic term explains the rest, so no effect is named on z.
    sig = SignificanceSection()
    contrib = _contrib([("gain_error", "dynamic", 2, 40.0), ("static_map", "generic", 2, 960.0)])
    contrib.z[0, 2] = 100.0
    stats = _stats()
    assert 40.0 < sig.min_axis_share * (stats.ss[2] - stats.noise[2])
    v = _verdicts(contrib, stats)
    assert v.per_axis["z"].verdict == "unexplained" and v.per_axis["z"].effects == []
    assert v.per_axis["z"].generic == ["static_map"] and v.partial == ["gain_error"]
