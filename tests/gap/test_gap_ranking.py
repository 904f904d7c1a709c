"""napas_gpt.gap.ranking: single fits on the training part scored on the held-out part.

Synthetic parts: a gap of known force terms plus white force noise on a standing stage,
whitened with the exact noise model of that noise. The oracles are least squares written
out in numpy on the whitened columns (the whitener itself is tested in test_gap_noise),
and the physics of the construction: the true term ranks first and explains the gap above
the floor, an unrelated one explains nothing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from gap_helpers import make_signals

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.gap.config import SignificanceSection
from napas_gpt.gap.equivalent_force import to_gap_domain
from napas_gpt.gap.fit import PartData, noise_product_var
from napas_gpt.gap.generic_candidates import Offset
from napas_gpt.gap.noise import NoiseModel
from napas_gpt.gap.ranking import (
    RankRow,
    generic_blocks,
    nuisance_model,
    rank_candidates,
    z_score,
)
from napas_gpt.gap.signals import Signals
from napas_gpt.gap.static_candidates import FrameCoupling
from napas_gpt.gap.terms import GENERIC_KIND, Basis, Candidate

FS = 2000.0
N = 4000  # samples per part (2 s)
T = 2 * N
Z = AXIS_NAMES.index("z")
SIGMA = 0.05  # white force noise [N] on every axis
SIG = SignificanceSection()
TIME = np.arange(T) / FS


def _sine(hz: float, phase: float = 0.0) -> np.ndarray:
    """A unit sinusoid over the log: whole cycles in each part, so distinct frequencies
    are orthogonal."""
    return np.sin(2 * np.pi * hz * TIME + phase)


A, B, C, D = _sine(3.0), _sine(7.0, 0.3), _sine(11.0, 1.1), _sine(5.0, 0.7)


class _Column(Candidate):
    """One parameter times a fixed column [N] on ``axes``, of any ``kind``, with optional
    (ignored) nonlinear parameters and search bounds."""

    def __init__(self, name, column, *, axes=(Z,), kind="dynamic", bounds=None):
        super().__init__(name=name)
        self.kind = kind  # type: ignore[misc]
        self.column = np.asarray(column, dtype=np.float64)
        self.axes = list(axes)
        self.bounds = dict(bounds or {})

    def nonlinear_bounds(self):
        return dict(self.bounds)

    def basis_names(self, nonlinear):
        return [f"{self.name}_gain"]

    def basis(self, signals, nonlinear):
        cols = np.zeros((len(signals), 6, 1))
        cols[:, self.axes, 0] = self.column[:, None]
        return Basis(cols, self.basis_names(nonlinear))


def _noise_model() -> NoiseModel:
    """The exact floor of white force noise ``SIGMA`` through the ZOH average: one-sided
    PSD 2 sigma^2 / fs cos^2(pi f / fs)."""
    return NoiseModel(
        fs=FS,
        white=np.full(6, 2.0 * SIGMA**2 / FS),
        sensor=np.zeros(6),
        corner_hz=50.0,
        floor=np.full(6, 1e-30),
        band_hz=(20.0, 900.0),
        misfit=np.zeros(6),
    )


def _signals() -> Signals:
    return make_signals(TIME)


def _parts(force: np.ndarray, noise: float = SIGMA, seed: int = 0) -> tuple[PartData, PartData]:
    """Training (first half) and held-out (second half) parts of a log whose gap is the
    force ``force`` (T, 6) [N] plus white force noise, in the equivalent-force domain."""
    rng = np.random.default_rng(seed)
    gap = to_gap_domain(force + noise * rng.standard_normal((T, 6)), "force", 1.0, 1 / FS)
    signals, model = _signals(), _noise_model()
    train = PartData("train", signals, gap, [(2, N)])
    heldout = PartData("heldout", signals, gap, [(N, T)])
    train.prepare(model)
    heldout.prepare(model)
    return train, heldout


def _on_z(column: np.ndarray) -> np.ndarray:
    out = np.zeros((T, 6))
    out[:, Z] = column
    return out


def _whitened(part: PartData, column: np.ndarray, axis: int = Z) -> np.ndarray:
    """A force column in the part's whitened gap domain (n,), computed here."""
    g = to_gap_domain(column[:, None], "force", 1.0, 1 / FS)
    g[:2] = 0.0
    return part.whitener.axis(g, axis)[:, 0]


def _rank(cands, train, heldout, nl=None, cache=None):
    """The ranking with no nonlinear parameters unless given. Ranking the same parts again
    needs the same ``cache``: the parts keep Gram products keyed by the id of its blocks."""
    single = {c.name: {} for c in cands} | (nl or {})
    return rank_candidates(cands, single, train, heldout, SIG, {} if cache is None else cache)


def _rows(ranking) -> dict[str, RankRow]:
    return {r.effect: r for r in ranking.rows}


def test_z_score_is_the_gain_over_twice_the_noise_std():
    """z = D / (2 sqrt(var)); without noise any gain is infinitely significant, none is 0."""
    assert z_score(3.0, 0.25) == pytest.approx(3.0)
    assert z_score(-1.0, 4.0) == pytest.approx(-0.25)
    assert z_score(1e-9, 0.0) == math.inf
    assert z_score(0.0, 0.0) == 0.0 and z_score(-1.0, 0.0) == 0.0


def test_the_true_term_ranks_first_and_an_unrelated_one_explains_nothing():
    """Gap = 0.8 N x (3 Hz sine) on z + noise: that term ranks first, significant, with its
    amplitude fitted and ~all of the gap above the floor explained; a 7 Hz term fits ~0
    and scores ~0 (not significant, not selectable); the rows are sorted by score."""
    train, heldout = _parts(_on_z(0.8 * A))
    truth, other = _Column("truth", A), _Column("other", B)
    ranking = _rank([other, truth], train, heldout)
    assert [r.effect for r in ranking.rows] == ["truth", "other"]
    rows = _rows(ranking)
    good, bad = rows["truth"], rows["other"]
    assert good.significant and good.z_score > 10 * SIG.z_critical
    assert good.params["truth_gain"] == pytest.approx(0.8, rel=1e-2)
    assert 97.0 < good.explained_heldout_pct <= 100.0
    assert good.explained_heldout_total_pct > 95.0 and good.explained_train_pct > 95.0
    assert set(good.per_axis_explained_pct) == {"z"}
    assert 97.0 < good.per_axis_explained_pct["z"] <= 100.0
    assert not bad.significant and abs(bad.z_score) < SIG.z_critical
    assert abs(bad.explained_heldout_pct) < 0.5 and abs(bad.params["other_gain"]) < 0.01
    assert ranking.alone_ok == {"other": False, "truth": True}
    scores = [r.explained_heldout_pct for r in ranking.rows]
    assert scores == sorted(scores, reverse=True)


@pytest.mark.parametrize("kind", [GENERIC_KIND, "dynamic"])
def test_scores_are_an_independent_least_squares_on_the_whitened_parts(kind):
    """Alone (a generic term, or a named one with no generic terms to rank beyond): theta
    from numpy lstsq on the training part, the held-out drop D = |y|^2 - |y - x theta|^2 in
    % of |y|^2 and in % of the gap above the floor, the training share, and
    z = D / (2 sqrt(var(p . noise)))."""
    train, heldout = _parts(_on_z(0.3 * A + 0.2 * B), seed=1)
    cand = _Column("a_term", A, kind=kind)
    ranking = _rank([cand], train, heldout)
    row = ranking.rows[0]
    xt, xh = _whitened(train, A), _whitened(heldout, A)
    theta = float(xt @ train.y[:, Z] / (xt @ xt))
    ss_t, ss_h = float(np.sum(train.y**2)), float(np.sum(heldout.y**2))
    ssr_t = (
        ss_t - float(np.sum(train.y[:, Z] ** 2)) + float(np.sum((train.y[:, Z] - theta * xt) ** 2))
    )
    gain = float(np.sum(heldout.y[:, Z] ** 2) - np.sum((heldout.y[:, Z] - theta * xh) ** 2))
    pred = np.zeros((heldout.n, 6))
    pred[:, Z] = theta * xh
    z = gain / (2.0 * math.sqrt(noise_product_var(pred, heldout)))
    assert row.params["a_term_gain"] == pytest.approx(theta, rel=1e-9)
    assert row.params["a_term_gain"] == pytest.approx(0.3, rel=2e-2)
    assert row.explained_heldout_total_pct == pytest.approx(100 * gain / ss_h, rel=1e-9)
    assert row.explained_train_pct == pytest.approx(100 * (ss_t - ssr_t) / ss_t, rel=1e-9)
    assert row.z_score == pytest.approx(z, rel=1e-9)
    # The gap above the floor is the sum of the energies of 0.3 A and 0.2 B: A's share
    # of it is 0.3^2 / (0.3^2 + 0.2^2) = 69 %.
    assert row.explained_heldout_pct == pytest.approx(100 * 0.09 / 0.13, abs=3.0)
    excess = float(np.sum(ranking.stats_h.ss) - np.sum(ranking.stats_h.noise))
    assert ranking.gap_energy == pytest.approx(excess, rel=1e-12)
    # a significant generic term is the nuisance model itself; a named term has none
    assert ranking.nuisance == ([cand] if kind == GENERIC_KIND else [])


def test_scores_are_invariant_to_the_scale_of_a_column():
    """The same term in other units (1e4 and 1e-6 times the column) scores the same; its
    parameter scales inversely."""
    train, heldout = _parts(_on_z(0.5 * A + 0.3 * B), seed=2)
    cands = [_Column("unit", A), _Column("big", 1e4 * A), _Column("tiny", 1e-6 * A)]
    rows = _rows(_rank(cands, train, heldout))
    ref = rows["unit"]
    for name, scale in (("big", 1e4), ("tiny", 1e-6)):
        row = rows[name]
        for field in ("explained_heldout_pct", "explained_train_pct", "z_score"):
            assert getattr(row, field) == pytest.approx(getattr(ref, field), rel=1e-9)
        assert row.params[f"{name}_gain"] * scale == pytest.approx(
            ref.params["unit_gain"], rel=1e-9
        )
        assert row.per_axis_explained_pct == pytest.approx(ref.per_axis_explained_pct, rel=1e-9)


def test_tied_candidates_score_the_same_and_keep_their_input_order():
    """Two candidates with the same column: identical scores, and the (stable) sort keeps
    them in the order they were given."""
    train, heldout = _parts(_on_z(0.5 * A), seed=3)
    first, second = _Column("zeta", A), _Column("alpha", A)
    ranking = _rank([first, second, _Column("other", C)], train, heldout)
    assert [r.effect for r in ranking.rows] == ["zeta", "alpha", "other"]
    a, b = ranking.rows[0].to_dict(), ranking.rows[1].to_dict()
    for d in (a, b):
        d.pop("effect")
        d["params"] = list(d["params"].values())
    assert a == b


def test_a_named_effect_is_scored_beyond_the_generic_terms():
    """Gap = 1.0 A + 0.3 B with a generic term A: a named term B is fitted jointly with it
    and scored by what it adds (numpy oracle); a named term A, which the generic term
    already explains, adds nothing but is still selectable (significant on its own)."""
    train, heldout = _parts(_on_z(1.0 * A + 0.3 * B), seed=4)
    generic = _Column("generic_a", A, kind=GENERIC_KIND)
    named_b, named_a = _Column("named_b", B), _Column("named_a", A)
    ranking = _rank([named_a, generic, named_b], train, heldout)
    assert ranking.nuisance == [generic]
    rows = _rows(ranking)
    xt = np.stack([_whitened(train, A), _whitened(train, B)], axis=1)
    xh = np.stack([_whitened(heldout, A), _whitened(heldout, B)], axis=1)
    yt, yh = train.y[:, Z], heldout.y[:, Z]
    th_joint, *_ = np.linalg.lstsq(xt, yt, rcond=None)
    th_base = float(xt[:, 0] @ yt / (xt[:, 0] @ xt[:, 0]))
    gain = float(np.sum((yh - th_base * xh[:, 0]) ** 2) - np.sum((yh - xh @ th_joint) ** 2))
    ssr_joint = float(np.sum((yt - xt @ th_joint) ** 2))
    ssr_base = float(np.sum((yt - th_base * xt[:, 0]) ** 2))
    ss_t, ss_h = float(np.sum(train.y**2)), float(np.sum(heldout.y**2))
    row = rows["named_b"]
    assert row.params == pytest.approx({"named_b_gain": th_joint[1]}, rel=1e-8)
    assert row.params["named_b_gain"] == pytest.approx(0.3, rel=2e-2)
    assert row.explained_heldout_total_pct == pytest.approx(100 * gain / ss_h, rel=1e-8)
    assert row.explained_train_pct == pytest.approx(100 * (ssr_base - ssr_joint) / ss_t, rel=1e-8)
    assert row.significant and ranking.alone_ok["named_b"]
    redundant = rows["named_a"]
    assert abs(redundant.explained_heldout_total_pct) < 1e-9  # (its z: see the next test)
    assert ranking.alone_ok["named_a"]  # significant from nothing: may replace the generic
    assert (
        rows["generic_a"].explained_heldout_total_pct > rows["named_b"].explained_heldout_total_pct
    )


def test_a_named_effect_that_adds_exactly_nothing_beyond_the_generic_terms_is_not_significant():
    """A frame coupling with a constant logged pose is a constant z force: exactly the
    generic offset on z. Beyond it, its held-out gain is 0 up to rounding, on every noise
    draw, and so it must not be significant on any (it is still selectable alone)."""
    significant = []
    for seed in range(10):
        train, heldout = _parts(_on_z(0.5 + 0.5 * A), seed=seed)
        train.signals.q_cm[:, 2] = 5e-6  # a constant airgap offset [m] (shared signals)
        cands = [Offset(axes="z"), FrameCoupling(), _Column("truth", A)]
        ranking = _rank(cands, train, heldout)
        assert [c.name for c in ranking.nuisance] == ["offset"]
        row = _rows(ranking)["frame_coupling"]
        assert abs(row.explained_heldout_total_pct) < 1e-9
        assert ranking.alone_ok["frame_coupling"]
        significant.append(row.significant)
    assert not any(significant)


def test_the_nuisance_model_keeps_only_generic_terms_that_transfer():
    """Forward selection among the generic terms under the held-out rule, in order of
    selection: the larger true term first, then the smaller; not an unrelated term, nor a
    term that fits only the training part (it makes the held-out gap worse)."""
    force = _on_z(1.0 * A + 0.4 * B)
    force[:N, Z] += 0.6 * D[:N]  # in the training log only
    train, heldout = _parts(force, seed=5)
    g_a, g_b = _Column("g_a", A, kind=GENERIC_KIND), _Column("g_b", B, kind=GENERIC_KIND)
    g_c, g_d = _Column("g_c", C, kind=GENERIC_KIND), _Column("g_d", D, kind=GENERIC_KIND)
    cands = [g_d, g_c, g_b, g_a, _Column("named", C)]
    single, cache = {c.name: {} for c in cands}, {}
    chosen = nuisance_model(cands, single, train, heldout, SIG, cache)
    assert chosen == [g_a, g_b]
    ranking = rank_candidates(cands, single, train, heldout, SIG, cache)
    assert ranking.nuisance == [g_a, g_b]
    d = _rows(ranking)["g_d"]
    assert d.explained_train_pct > 10.0  # it does fit the training part ...
    assert d.explained_heldout_pct < 0.0 and not d.significant  # ... and not the held-out
    assert not ranking.alone_ok["g_d"] and not ranking.alone_ok["g_c"]
    no_generic = [_Column("named_a", A)]
    assert nuisance_model(no_generic, {"named_a": {}}, train, heldout, SIG, cache) == []


def test_a_nonlinear_parameter_on_its_search_bound_is_flagged_and_not_selectable():
    """The true term with its (inert) nonlinear parameter at the edge of its range: still
    significant, but the parameter is reported on the bound and the term not selectable;
    inside the range it is selectable. The parameter is reported with the fit."""
    train, heldout = _parts(_on_z(0.5 * A), seed=6)
    cand = _Column("bounded", A, bounds={"tau": (0.0, 1.0)})
    cache: dict = {}
    at_edge = _rank([cand], train, heldout, {"bounded": {"tau": 0.0}}, cache)
    row = at_edge.rows[0]
    assert row.significant and row.on_bound == ["tau"]
    assert row.params["tau"] == 0.0 and at_edge.alone_ok == {"bounded": False}
    inside = _rank([cand], train, heldout, {"bounded": {"tau": 0.5}}, cache)
    assert inside.rows[0].on_bound == [] and inside.alone_ok == {"bounded": True}


def test_degenerate_inputs_give_zero_scores_not_nans():
    """A term that is zero everywhere: no gain, z 0, no axis; a gap that is exactly zero:
    every share 0 (no division by a zero energy), a positive gap energy."""
    train, heldout = _parts(_on_z(0.5 * A), seed=7)
    ranking = _rank([_Column("nothing", np.zeros(T)), _Column("truth", A)], train, heldout)
    row = _rows(ranking)["nothing"]
    assert row.explained_heldout_pct == 0.0 and row.explained_train_pct == 0.0
    assert row.z_score == 0.0 and not row.significant and row.per_axis_explained_pct == {}
    assert ranking.rows[-1].effect == "nothing" and not ranking.alone_ok["nothing"]
    train0, heldout0 = _parts(np.zeros((T, 6)), noise=0.0)
    flat = _rank([_Column("truth", A)], train0, heldout0)
    row = flat.rows[0]
    values = [row.explained_heldout_pct, row.explained_heldout_total_pct, row.explained_train_pct]
    assert values == [0.0, 0.0, 0.0] and row.z_score == 0.0 and not row.significant
    assert math.isfinite(flat.gap_energy) and flat.gap_energy > 0


def test_per_axis_shares_cover_the_axes_a_term_acts_on():
    """A term on x and z explains both axes' gaps; the other axes are not listed."""
    force = np.zeros((T, 6))
    force[:, 0], force[:, Z] = 0.4 * A, 0.4 * A
    train, heldout = _parts(force, seed=8)
    row = _rank([_Column("xz", A, axes=(0, Z))], train, heldout).rows[0]
    assert set(row.per_axis_explained_pct) == {"x", "z"}
    assert all(95.0 < v <= 100.0 for v in row.per_axis_explained_pct.values())


def test_generic_blocks_are_the_generic_terms_whitened_on_the_part():
    train, _ = _parts(_on_z(0.5 * A), seed=9)
    cands = [_Column("named", B), _Column("g", A, kind=GENERIC_KIND)]
    blocks = generic_blocks(cands, {}, train, {})
    assert len(blocks) == 1 and set(blocks[0].free) == {Z} and blocks[0].p == 1
    np.testing.assert_allclose(blocks[0].free[Z][:, 0], _whitened(train, A), rtol=1e-12)


def test_rank_row_dict_is_a_deep_copy_in_field_order():
    row = RankRow("e", "dynamic", 50.0, 40.0, 60.0, 7.0, True, {"k": 1.0}, {"z": 50.0})
    d = row.to_dict()
    assert list(d) == [
        "effect",
        "kind",
        "explained_heldout_pct",
        "explained_heldout_total_pct",
        "explained_train_pct",
        "z_score",
        "significant",
        "params",
        "per_axis_explained_pct",
        "on_bound",
    ]
    d["params"]["k"] = 2.0
    d["on_bound"].append("tau")
    assert row.params == {"k": 1.0} and row.on_bound == []
