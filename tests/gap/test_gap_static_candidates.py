"""napas_gpt.gap.static_candidates: the z-force bases of the pose against their documented
formulas in the coil frame, and against the twin's static fields (a least-squares fit of a
candidate's columns to the twin's force recovers the twin's constants and magnet pitch)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize
import torch
from gap_helpers import make_signals

from napas_gpt.errors import NapasError
from napas_gpt.gap.signals import Signals
from napas_gpt.gap.static_candidates import FrameCoupling, MagnetPitchRipple, TiltTrend
from napas_gpt.twin import effects as twin

FS = 2000.0
T = 600
Z = 2


def _signals(seed: int = 0) -> Signals:
    """Measured positions spread over the stage range with a um / urad coil/metrology pose;
    the reference is offset by 1 mm, so a basis of the reference would not match."""
    rng = np.random.default_rng(seed)
    q = np.zeros((T, 6))
    q[:, :2] = rng.uniform(0.0, 0.11, (T, 2))
    q[:, 2:] = 1e-6 * rng.standard_normal((T, 4))
    q_cm = np.zeros((T, 6))
    q_cm[:, :3] = 5e-6 * rng.standard_normal((T, 3))  # x, y, z offsets [m]
    q_cm[:, 3:] = 2e-5 * rng.standard_normal((T, 3))  # chi, psi, zeta [rad]
    return make_signals(np.arange(T) / FS, ref=q + 1e-3, q=q, q_cm=q_cm)


@pytest.fixture(scope="module")
def signals() -> Signals:
    return _signals()


def _coil_frame(signals: Signals) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) = (x + x_c - zeta y, y + y_c + zeta x) of the measured position, written out."""
    x, y = signals.q[:, 0], signals.q[:, 1]
    xc, yc, zeta = signals.q_cm[:, 0], signals.q_cm[:, 1], signals.q_cm[:, 5]
    return x + xc - zeta * y, y + yc + zeta * x


def _twin_force(effect, signals: Signals) -> np.ndarray:
    """The twin's static force [N] at w = [x, y, coil/metrology pose] of the log."""
    w = torch.as_tensor(np.concatenate([signals.xy, signals.q_cm], axis=1))
    return effect(w).numpy()


def _fit_z(columns: np.ndarray, force: np.ndarray) -> tuple[np.ndarray, float]:
    """Least squares of a z force (T,) on the z columns (T, p): parameters, relative residual."""
    a = columns[:, Z, :]
    theta, *_ = np.linalg.lstsq(a, force, rcond=None)
    return theta, float(np.linalg.norm(force - a @ theta) / np.linalg.norm(force))


def _only_on(columns: np.ndarray, axis: int) -> bool:
    return not np.any(np.delete(columns, axis, axis=1))


# --------------------------------------------------------------------------------------
# Magnet pitch ripple
# --------------------------------------------------------------------------------------


def test_ripple_columns_are_harmonics_and_products_in_the_coil_frame(signals):
    """Per harmonic cos/sin(h k u), cos/sin(h k v), then the four fundamental products,
    k = 2 pi / pitch, on z only, with (u, v) the measured position in the coil frame."""
    pitch = 0.027
    cand = MagnetPitchRipple(pitch=pitch, harmonics=2)
    basis = cand.basis(signals, {})
    assert basis.names == [
        "cos_1u",
        "sin_1u",
        "cos_1v",
        "sin_1v",
        "cos_2u",
        "sin_2u",
        "cos_2v",
        "sin_2v",
        "cos_u_cos_v",
        "cos_u_sin_v",
        "sin_u_cos_v",
        "sin_u_sin_v",
    ]
    u, v = _coil_frame(signals)
    k = 2 * np.pi / pitch
    cols = []
    for h in (1, 2):
        cols += [np.cos(h * k * u), np.sin(h * k * u), np.cos(h * k * v), np.sin(h * k * v)]
    cu, su, cv, sv = np.cos(k * u), np.sin(k * u), np.cos(k * v), np.sin(k * v)
    cols += [cu * cv, cu * sv, su * cv, su * sv]
    np.testing.assert_allclose(basis.columns[:, Z, :], np.stack(cols, 1), rtol=0, atol=1e-12)
    assert _only_on(basis.columns, Z)
    plain = MagnetPitchRipple(pitch=pitch, harmonics=1, cross_terms=False, axis="rz")
    assert plain.basis_names({}) == ["cos_1u", "sin_1u", "cos_1v", "sin_1v"]
    columns = plain.basis(signals, {}).columns
    assert _only_on(columns, 5)
    np.testing.assert_allclose(columns[:, 5, :], np.stack(cols[:4], 1), rtol=0, atol=1e-12)


def test_ripple_fit_recovers_the_twin_amplitudes_and_phase_signs(signals):
    """The twin's ripple (fundamental A_1 with phases, cross term, harmonics 2 and 3) lies
    in the span of the H = 3 basis at its pitch: the fit is exact, the harmonic amplitudes
    are the twin's and the fundamental's cos/sin split is A_1 (cos phi, -sin phi)."""
    eff = twin.MagnetPitchRipple()  # pitch 27 mm, A_1 3 N, A_11 1 N, (2, .35), (3, .45)
    force = _twin_force(eff, signals)
    cand = MagnetPitchRipple(pitch=0.027, harmonics=3)
    theta, rel = _fit_z(cand.basis(signals, {}).columns, force)
    assert rel < 1e-10
    p = cand.parameters(theta, {})
    assert p["pitch"] == 0.027
    for h, amp in ((1, 3.0), (2, 0.35), (3, 0.45)):
        assert p[f"amplitude_{h}_u"] == pytest.approx(amp, rel=1e-8)
        assert p[f"amplitude_{h}_v"] == pytest.approx(amp, rel=1e-8)
    px, py = 0.4, -0.9
    assert p["cos_1u"] == pytest.approx(3.0 * math.cos(px), rel=1e-8)
    assert p["sin_1u"] == pytest.approx(-3.0 * math.sin(px), rel=1e-8)
    assert p["sin_1v"] == pytest.approx(-3.0 * math.sin(py), rel=1e-8)
    # cos(ku + px) cos(kv + py), expanded
    cross = [
        math.cos(px) * math.cos(py),
        -math.cos(px) * math.sin(py),
        -math.sin(px) * math.cos(py),
        math.sin(px) * math.sin(py),
    ]
    np.testing.assert_allclose(theta[-4:], cross, rtol=1e-8)


def test_ripple_pitch_search_range_and_grid_find_the_twin_pitch(signals):
    """Unfixed, the pitch [m] is searched in the documented 15-40 mm on a 49-point log grid;
    the least-squares misfit over it has its minimum at the twin's 27 mm pitch."""
    cand = MagnetPitchRipple()
    assert cand.nonlinear_bounds() == {"pitch": (0.015, 0.04)}
    grid = cand.nonlinear_grid("pitch")
    assert len(grid) == 49
    np.testing.assert_allclose(grid[[0, -1]], [0.015, 0.04], rtol=1e-12)
    np.testing.assert_allclose(np.diff(np.log(grid)), math.log(0.04 / 0.015) / 48, rtol=1e-9)
    force = _twin_force(twin.MagnetPitchRipple(pitch=0.027), signals)

    def misfit(pitch: float) -> float:
        return _fit_z(cand.basis(signals, {"pitch": pitch}).columns, force)[1]

    values = [misfit(p) for p in grid]
    i = int(np.argmin(values))
    assert abs(grid[i] - 0.027) < np.max(np.diff(grid))
    res = scipy.optimize.minimize_scalar(
        misfit, bounds=(grid[i - 1], grid[i + 1]), method="bounded", options={"xatol": 1e-9}
    )
    assert res.x == pytest.approx(0.027, abs=1e-7) and res.fun < 1e-6
    assert MagnetPitchRipple(pitch=0.03).nonlinear_bounds() == {}


def test_ripple_shifts_with_the_coil_pose(signals):
    """A coil/metrology x offset of 1 mm gives the basis of the stage moved by 1 mm (the
    ripple is fixed to the coils), not the basis of the unshifted position (no yaw here:
    with one, moving x also moves v by zeta x)."""
    cand = MagnetPitchRipple(pitch=0.027, harmonics=1, cross_terms=False)
    shifted, moved, still = _signals(1), _signals(1), _signals(1)
    for s in (shifted, moved, still):
        s.q_cm[:, 5] = 0.0
    shifted.q_cm[:, 0] += 1e-3
    moved.q[:, 0] += 1e-3
    np.testing.assert_allclose(
        cand.basis(shifted, {}).columns, cand.basis(moved, {}).columns, atol=1e-9
    )
    assert np.max(np.abs(cand.basis(shifted, {}).columns - cand.basis(still, {}).columns)) > 0.1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pitch": 0.0}, "pitch must be > 0 m"),
        ({"pitch_range": (0.0, 0.04)}, "pitch_range must be > 0 m"),
        ({"pitch_range": (0.04, 0.015)}, "low < high"),
        ({"harmonics": 0}, "harmonics must be >= 1"),
        ({"axis": "all"}, "expected one axis"),
    ],
)
def test_ripple_bad_settings(kwargs, match):
    with pytest.raises(NapasError, match=match):
        MagnetPitchRipple(**kwargs)


# --------------------------------------------------------------------------------------
# Frame coupling
# --------------------------------------------------------------------------------------


def test_frame_coupling_fit_recovers_the_twin_stiffnesses(signals):
    """Columns x_M^C, y_M^C, z_M^C on z: the fit returns the twin's k_x, k_y, k_z [N/m]."""
    cand = FrameCoupling()
    basis = cand.basis(signals, {})
    assert basis.names == ["x_stiffness", "y_stiffness", "gap_stiffness"]
    assert np.array_equal(basis.columns[:, Z, :], signals.q_cm[:, :3]) and _only_on(
        basis.columns, Z
    )
    eff = twin.FrameCoupling(gap_stiffness=1.0e5, x_stiffness=1.5e4, y_stiffness=-1.0e4)
    theta, rel = _fit_z(basis.columns, _twin_force(eff, signals))
    assert rel < 1e-12
    assert cand.parameters(theta, {}) == pytest.approx(
        {"x_stiffness": 1.5e4, "y_stiffness": -1.0e4, "gap_stiffness": 1.0e5}, rel=1e-9
    )


def test_frame_coupling_smoothing_is_a_centred_edge_held_moving_mean(signals):
    """``smoothing`` [s] = 5 samples: the mean of samples k-2..k+2 (ends held), so a ramp
    passes unchanged (no lag) and a constant has no droop at the ends."""
    cand = FrameCoupling(smoothing=5 / FS)
    pose = signals.q_cm[:, :3]
    idx = np.clip(np.arange(T)[:, None] + np.arange(-2, 3)[None, :], 0, T - 1)
    expected = pose[idx].mean(axis=1)
    np.testing.assert_allclose(cand.basis(signals, {}).columns[:, Z, :], expected, atol=1e-18)
    ramp = _signals(2)
    ramp.q_cm[:, :3] = np.arange(T)[:, None] * np.array([1e-8, -2e-8, 3e-8]) + 1e-6
    cols = cand.basis(ramp, {}).columns[:, Z, :]
    np.testing.assert_allclose(cols[2:-2], ramp.q_cm[2:-2, :3], rtol=0, atol=1e-18)
    flat = _signals(2)
    flat.q_cm[:, :3] = 4e-6
    np.testing.assert_allclose(cand.basis(flat, {}).columns[:, Z, :], 4e-6, rtol=1e-12)
    # under one sample of smoothing: the pose as it is
    assert np.array_equal(FrameCoupling(smoothing=0.2 / FS).basis(signals, {}).columns[:, Z], pose)


@pytest.mark.parametrize("smoothing", [-1e-3, math.nan, math.inf])
def test_frame_coupling_rejects_a_bad_smoothing(smoothing):
    with pytest.raises(NapasError, match="smoothing must be >= 0 s"):
        FrameCoupling(smoothing=smoothing)


# --------------------------------------------------------------------------------------
# Tilt trend
# --------------------------------------------------------------------------------------


def test_tilt_columns_are_slopes_about_the_centre_and_the_drift_term(signals):
    """u - u0, v - v0, psi (u - u0) - chi (v - v0) [m, on z], and a unit intercept only if
    asked for."""
    center = (0.05, 0.06)
    cand = TiltTrend(center=center, intercept=True)
    basis = cand.basis(signals, {})
    assert basis.names == ["slope_u", "slope_v", "gap_stiffness", "offset"]
    u, v = _coil_frame(signals)
    du, dv = u - center[0], v - center[1]
    chi, psi = signals.q_cm[:, 3], signals.q_cm[:, 4]
    expected = np.stack([du, dv, psi * du - chi * dv, np.ones(T)], axis=1)
    np.testing.assert_allclose(basis.columns[:, Z, :], expected, rtol=1e-13, atol=1e-18)
    assert _only_on(basis.columns, Z)
    assert TiltTrend(drift_terms=False).basis_names({}) == ["slope_u", "slope_v"]


def test_tilt_fit_recovers_the_twin_static_tilts_and_gap_stiffness(signals):
    """The twin's k_g [(psi0 + psi)(u - u0) - (chi0 + chi)(v - v0)] at the default centre:
    slope_u = k_g psi0, slope_v = -k_g chi0 [N/m], gap_stiffness = k_g."""
    kg, chi0, psi0 = 4.0e4, -120e-6, 180e-6
    eff = twin.TiltTrend(gap_stiffness=kg, chi0=chi0, psi0=psi0)
    cand = TiltTrend()
    assert cand.center == (0.055, 0.055)
    theta, rel = _fit_z(cand.basis(signals, {}).columns, _twin_force(eff, signals))
    assert rel < 1e-9
    p = cand.parameters(theta, {})
    assert p["slope_u"] == pytest.approx(kg * psi0, rel=1e-7)
    assert p["slope_v"] == pytest.approx(-kg * chi0, rel=1e-7)
    assert p["gap_stiffness"] == pytest.approx(kg, rel=1e-6)


@pytest.mark.parametrize("center", ["middle", (0.05,), None])
def test_tilt_rejects_a_bad_centre(center):
    with pytest.raises(NapasError, match=r"center must be \[u0, v0\] in m"):
        TiltTrend(center=center)
