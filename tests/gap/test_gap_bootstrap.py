"""Block bootstrap: resampling bookkeeping, intervals, selection frequency, confusion."""

from __future__ import annotations

import numpy as np
import pytest
from gap_helpers import FS, equivalent_force_noise, noise_part

from napas_gpt.gap.bootstrap import (
    BlockResampler,
    confusion_pairs,
    energy_interval,
    selection_frequency,
)
from napas_gpt.gap.generic_candidates import Offset, TimeDrift
from napas_gpt.gap.noise import estimate_noise
from napas_gpt.gap.terms import Basis, Candidate, place_columns


class _XAndZ(Candidate):
    """A named term with a 1.3 Hz column on x and a 0.7 Hz column on z (log time)."""

    name = "x_and_z"
    kind = "dynamic"

    def basis_names(self, nonlinear):
        return ["on_x", "on_z"]

    def basis(self, signals, nonlinear):
        t = np.arange(len(signals)) / FS
        cols = [(0, np.sin(2 * np.pi * 1.3 * t)), (2, np.sin(2 * np.pi * 0.7 * t))]
        return Basis(place_columns(signals.q, cols), self.basis_names(nonlinear))


@pytest.fixture(scope="module")
def parts():
    n = 8000
    noise = estimate_noise(
        equivalent_force_noise(20000, 0.01, 5e-9, 3), [(2, 20000)], FS, (20.0, 0.45), 50.0, 512
    )
    t = np.arange(n) / FS
    out = []
    for seed in (11, 12):
        x = equivalent_force_noise(n, 0.01, 5e-9, seed)
        x[:, 2] += 0.1 * t / t[-1]  # a drift on z
        part = noise_part(x, noise)
        out.append(part)
    out[1].name = "heldout"
    return out


def test_resampler_blocks_cover_the_rows(parts):
    rs = BlockResampler.of(parts[0], 0.5)
    assert rs.block_rows().sum() == parts[0].n and rs.n_blocks == int(np.ceil(parts[0].n / 1000))
    c = rs.counts(np.random.default_rng(0))
    assert c.sum() == rs.n_blocks
    x = np.ones((parts[0].n, 2))
    assert np.allclose(rs.block_sums(x)[:, 0], rs.block_rows())


def test_interval_brackets_the_point_estimate(parts):
    part = parts[1]
    floor = part.noise_floor
    v = floor.whitened_variance(part.whitener.noise)
    s = floor.whitened_energy_std_per_sample(part.whitener.noise)
    after = part.y.copy()
    after[:, 2] = part.y[:, 2] - np.mean(part.y[:, 2])
    out = energy_interval(BlockResampler.of(part, 0.5), part.y, after, v, s, [2], 5.0, 200, 0)
    ss, ssr = float(np.sum(part.y[:, 2] ** 2)), float(np.sum(after[:, 2] ** 2))
    point = 100 * (ss - ssr) / max(ss - v[2] * part.n, ss - ssr)
    lo, hi = out["explained_ci"]
    assert lo <= point <= hi and hi - lo < 50


def test_a_clear_drift_is_selected_in_every_resample(parts):
    train, heldout = parts
    cands = [TimeDrift(degree=1, axes="z"), Offset(axes="x")]
    nl = {c.name: {} for c in cands}
    noise_var = float(np.max(heldout.noise_floor.whitened_variance(heldout.whitener.noise)))
    freq = selection_frequency(
        cands,
        nl,
        {"drift": True, "offset": True},
        train,
        heldout,
        {},
        z_critical=5.0,
        min_step_fraction=0.2,
        max_effects=4,
        noise_var=noise_var,
        block_s=0.5,
        n_resamples=30,
        seed=0,
    )
    assert freq["drift"] == 1.0 and freq["offset"] < 0.2
    conf = confusion_pairs(cands, nl, ["drift", "offset"], train, heldout, {})
    assert np.allclose(np.diag(conf["correlation"]), 1.0) and conf["confused"] == []


def test_an_effect_of_one_axis_beside_a_larger_gap_is_selected_on_that_axis():
    """The axis rule: the term explains x (its 1.3 Hz force is there) but a 3.1 Hz gap ten
    times larger on z, which no term explains, keeps its pooled share under the 20 % step;
    it passes on x alone, as the forward selection names it (napas_gpt.gap.forward)."""
    noise = estimate_noise(
        equivalent_force_noise(20000, 0.01, 5e-9, 3), [(2, 20000)], FS, (20.0, 0.45), 50.0, 512
    )
    n = 8000
    t = np.arange(n) / FS
    parts = []
    for seed, name in ((21, "train"), (22, "heldout")):
        x = equivalent_force_noise(n, 0.01, 5e-9, seed)
        x[:, 0] += 0.02 * np.sin(2 * np.pi * 1.3 * t)
        x[:, 2] += 0.1 * np.sin(2 * np.pi * 3.1 * t + seed)
        part = noise_part(x, noise)
        part.name = name
        parts.append(part)
    train, heldout = parts
    cand = _XAndZ()
    v = heldout.noise_floor.whitened_variance(heldout.whitener.noise)
    kwargs = dict(
        z_critical=5.0, min_step_fraction=0.2, max_effects=4, block_s=0.5, n_resamples=20, seed=0
    )
    args = ([cand], {"x_and_z": {}}, {"x_and_z": True}, train, heldout, {})
    assert selection_frequency(*args, noise_var=v, **kwargs)["x_and_z"] == 1.0
    # The pooled step alone would not take it (a generic term gets no axis rule).
    generic = type("Generic", (_XAndZ,), {"kind": "generic"})()
    args = ([generic], *args[1:])
    assert selection_frequency(*args, noise_var=v, **kwargs)["x_and_z"] == 0.0


def test_an_effect_that_loses_pooled_is_still_tried_on_its_own_axis():
    """The axis rule does not need a pooled gain: the term's z column fits the training
    part's 0.7 Hz z force, which has the other sign on the held-out part, so pooled it
    raises the held-out energy; on x alone (its 1.3 Hz force, the same on both parts) it
    passes, and it is named there (napas_gpt.gap.forward applies the same rule)."""
    noise = estimate_noise(
        equivalent_force_noise(20000, 0.01, 5e-9, 3), [(2, 20000)], FS, (20.0, 0.45), 50.0, 512
    )
    n = 8000
    t = np.arange(n) / FS
    parts = []
    for seed, name, sign in ((31, "train", 1.0), (32, "heldout", -1.0)):
        x = equivalent_force_noise(n, 0.01, 5e-9, seed)
        x[:, 0] += 0.02 * np.sin(2 * np.pi * 1.3 * t)
        x[:, 2] += sign * 0.05 * np.sin(2 * np.pi * 0.7 * t)
        part = noise_part(x, noise)
        part.name = name
        parts.append(part)
    train, heldout = parts
    v = heldout.noise_floor.whitened_variance(heldout.whitener.noise)
    kwargs = dict(
        z_critical=5.0, min_step_fraction=0.2, max_effects=4, block_s=0.5, n_resamples=20, seed=0
    )
    args = ([_XAndZ()], {"x_and_z": {}}, {"x_and_z": True}, train, heldout, {})
    assert selection_frequency(*args, noise_var=v, **kwargs)["x_and_z"] == 1.0


@pytest.mark.slow
def test_bootstrap_interval_covers_the_population_share():
    """90 % CI coverage on a known answer: a gap of an offset (explained by the fitted
    Offset term) and a 1.7 Hz sine (not explained); the population share is the same fitted
    term's share on a 5x longer independent realisation. Issue target: >= 80 % of 20 seeds."""
    from napas_gpt.gap.fit import CandidateSet, LinearFit, predict_blocks

    noise = estimate_noise(
        equivalent_force_noise(20000, 0.01, 5e-9, 3), [(2, 20000)], FS, (20.0, 0.45), 50.0, 512
    )
    cand = Offset(axes="z")
    model = CandidateSet([cand], [{}])

    def make(n, seed, name):
        t = np.arange(n) / FS
        x = equivalent_force_noise(n, 0.01, 5e-9, seed)
        x[:, 2] += 0.004 + 0.004 * np.sin(2 * np.pi * 1.7 * t + 0.3)
        part = noise_part(x, noise)
        part.name = name
        return part

    def share(part, theta):
        pred = predict_blocks(model.blocks(part, {}), theta, part.n)
        v = part.noise_floor.whitened_variance(part.whitener.noise)[2]
        ss = float(np.sum(part.y[:, 2] ** 2))
        ssr = float(np.sum((part.y[:, 2] - pred[:, 2]) ** 2))
        return 100.0 * (ss - ssr) / max(ss - v * part.n, ss - ssr), pred

    covered = 0
    for seed in range(20):
        train = make(8000, 10 + seed, "train")
        theta, _ = LinearFit(train).solve(model.blocks(train, {}))
        test = make(8000, 100 + seed, "test")
        _, pred = share(test, theta)
        floor = test.noise_floor
        ci = energy_interval(
            BlockResampler.of(test, 0.5),
            test.y,
            test.y - pred,
            floor.whitened_variance(test.whitener.noise),
            floor.whitened_energy_std_per_sample(test.whitener.noise),
            [2],
            5.0,
            200,
            seed,
        )["explained_ci"]
        truth, _ = share(make(40000, 1000 + seed, "population"), theta)
        covered += ci[0] <= truth <= ci[1]
    print(f"bootstrap CI coverage: {covered} of 20 seeds")
    assert covered >= 16, covered
