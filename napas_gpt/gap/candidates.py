r"""Candidate library: named physical terms the nominal sim may be missing.

Every candidate follows the twin's ``Effect`` idea -- a named physical term with physical
parameters -- but is parametrised here, for fitting, without any knowledge of how (or
whether) a twin implements it: the gap package never imports the twin package.

A candidate enters the loop in one of two places (``enters``):

``"force"``
    an extra plant input force/torque :math:`\Delta F` (T x 6, N / N m), added to the
    commanded wrench. Its equivalent force is the term itself.
``"measurement"``
    an extra error :math:`s` (T x 6, m / rad) on the measured pose ``q``; the controller
    acts on it. With :math:`y` the true pose, :math:`q = y + s`, and the equivalent force
    seen in a log is :math:`P^{-1} s = m\, \ddot s` (see :mod:`napas_gpt.gap.replay`): in the
    true position the error appears through the complementary sensitivity,
    :math:`\Delta y = -T s`, and in the *measured* error through the sensitivity,
    :math:`\Delta e = -S s = -PS\,(P^{-1} s)`.

A candidate is linear in its *linear* parameters :math:`\theta` for fixed *nonlinear* ones
:math:`\eta` (the magnet pitch, the delay):

.. math:: \Delta F(\theta, \eta) = o(\eta) + \sum_i \theta_i\, \phi_i(\eta)

with basis columns :math:`\phi_i` (T x 6 each) and an optional fixed offset :math:`o` (the
delay term, whose gain is physically 1). :class:`Basis` holds them; the attribution fits
:math:`\theta` by least squares and :math:`\eta` by bounded 1-D searches.

Signals
-------
Candidates read a log only through :class:`Signals`: the reference and its derivatives,
the measured pose, the coil/metrology pose ``q_cm`` and the commanded wrench
``f_cmd = f_fb + f_ff``. Static terms use the *measured* in-plane position (nanometre
noise), in the coil frame (:func:`coil_frame_position`): it is where the stage was, and
with the reference instead the map's gradient times the tracking error (700 N/m x um for
the ripple) would look like a gap.

Writing your own candidate
--------------------------
Subclass :class:`Candidate`, set ``name``, ``kind`` and ``enters``, implement
:meth:`Candidate.basis` (and :meth:`Candidate.parameters` for readable names), and add it to
the ``gap.candidates`` config::

    gap:
      candidates:
        cable_slab:
          _target_: mylab.gap.CableSlab
          stiffness_guess: 120.0

Without a :meth:`Candidate.loop_term` override, re-simulation adds the fitted term along
the logged trajectory (open-loop injection), which is exact for terms that depend only on
the reference, the pose and time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from napas_gpt.data.log import AXES, ClosedLoopLog
from napas_gpt.errors import NapasError

FloatArray = NDArray[np.float64]

__all__ = [
    "AXIS_INDEX",
    "ActuatorDelay",
    "Basis",
    "Candidate",
    "EddyDamping",
    "ExogenousTerm",
    "ForceCrosstalk",
    "FrameCoupling",
    "GainError",
    "LoopState",
    "LoopTerm",
    "MagnetPitchRipple",
    "SensorPeriodicError",
    "Signals",
    "TiltTrend",
    "POSE_LOWPASS_HZ",
    "build_candidates",
    "coil_frame_position",
    "default_candidates",
    "signals_from_log",
]

#: Axis name -> column of the T x 6 channels.
AXIS_INDEX: dict[str, int] = {name: i for i, name in enumerate(AXES)}


# --------------------------------------------------------------------------------------
# Signals: what a candidate may read from a log
# --------------------------------------------------------------------------------------


@dataclass
class Signals:
    """Per-sample signals of one log, as candidates see them (SI units, T samples).

    Attributes:
        t: time (T,) [s]; fs: sample rate [Hz].
        ref, ref_vel, ref_acc, ref_jerk: reference pose and its first three derivatives
            (T x 6) [m, m/s, m/s^2, m/s^3 / rad ...], central differences of ``ref``.
        q: measured pose (T x 6); q_cm: coil/metrology pose x, y, z, chi, psi, zeta (T x 6),
            low-passed (:func:`signals_from_log`), for the candidates' regressors;
            q_cm_raw: as logged, for the sim's static model (:attr:`w`).
        vel: velocity of the measured pose (T x 6), zero-phase low-passed at
            :data:`VELOCITY_LOWPASS_HZ` before the central difference (the sensor noise
            would dominate it otherwise); it includes the tracking-error motion the
            reference lacks.
        f_cmd: commanded wrench f_fb + f_ff (T x 6) [N, N m].
        masses: per-axis mass / inertia (6,) [kg, kg m^2].
        source: where the signals came from (for messages).
    """

    t: FloatArray
    fs: float
    ref: FloatArray
    ref_vel: FloatArray
    ref_acc: FloatArray
    ref_jerk: FloatArray
    q: FloatArray
    q_cm: FloatArray
    f_cmd: FloatArray
    masses: FloatArray
    source: str = "<memory>"
    vel: FloatArray | None = None
    q_cm_raw: FloatArray | None = None

    @property
    def ts(self) -> float:
        return 1.0 / self.fs

    def __len__(self) -> int:
        return len(self.t)

    @property
    def xy(self) -> FloatArray:
        """Measured in-plane position (T x 2) [m]: where the stage actually was."""
        return self.q[:, :2]

    @property
    def w(self) -> FloatArray:
        """GP input (T x 8): measured x, y and the logged coil/metrology pose (eq. 8).

        The pose as logged (not low-passed): it is what the sim's learned model sees; its
        estimation noise then enters the gap as white force, which the noise floor models
        (a low-passed pose would make it coloured, below the floor's band).
        """
        pose = self.q_cm if self.q_cm_raw is None else self.q_cm_raw
        return np.concatenate([self.xy, pose], axis=1)


def _hold_nan(a: FloatArray) -> FloatArray:
    """Forward-fill non-finite rows (then back-fill the head) so filters can run.

    Only for computing derivatives and sim inputs; every affected sample is excluded from
    statistics and fits by the validity mask, so nothing is interpolated into results.
    """
    out = np.array(a, dtype=np.float64, copy=True)
    bad = ~np.isfinite(out)
    if not bad.any():
        return out
    for j in range(out.shape[1]):
        col = out[:, j]
        ok = np.isfinite(col)
        if not ok.any():
            col[:] = 0.0
            continue
        idx = np.where(ok, np.arange(len(col)), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.argmax(ok))
        idx[:first] = first
        out[:, j] = col[idx]
    return out


#: Default low-pass of the logged coil/metrology pose [Hz] (see :func:`signals_from_log`).
POSE_LOWPASS_HZ = 10.0
#: Low-pass of the measured pose before its velocity is taken [Hz]: the tracking-error
#: motion lies below the ~10 Hz loop bandwidth, while the differentiated sensor noise
#: grows with frequency -- and that noise is in the gap itself (a z damping fitted on it
#: would find spurious "damping").
VELOCITY_LOWPASS_HZ = 30.0


def signals_from_log(
    log: ClosedLoopLog, masses: Sequence[float], pose_lowpass_hz: float | None = POSE_LOWPASS_HZ
) -> Signals:
    """:class:`Signals` of a log; derivatives of the reference by central differences.

    The coil/metrology pose of the candidates' regressors is low-passed (zero phase, 2nd
    order, ``pose_lowpass_hz``; None or 0: raw): the frame moves on its air mounts at a few
    Hz at most, while its estimate carries white noise, which in a regressor would bias
    pose couplings low (errors in variables) and let a pose coupling "explain" the white
    force the noise injects through the sim's static model (1e5 N/m on the airgap: ~0.01 N),
    which belongs to the noise floor.
    """
    import scipy.signal

    ts = 1.0 / log.sample_rate
    ref = _hold_nan(log.ref)
    vel = np.gradient(ref, ts, axis=0)
    acc = np.gradient(vel, ts, axis=0)
    jerk = np.gradient(acc, ts, axis=0)
    q = _hold_nan(log.q)
    sos = scipy.signal.butter(
        4, min(VELOCITY_LOWPASS_HZ, 0.45 * log.sample_rate), fs=log.sample_rate, output="sos"
    )
    q_smooth = (
        np.ascontiguousarray(scipy.signal.sosfiltfilt(sos, q, axis=0, padtype="even"))
        if len(q) > 27
        else q
    )
    q_cm_raw = _hold_nan(log.q_cm)
    q_cm = q_cm_raw
    if pose_lowpass_hz and len(q_cm) > 15:
        cutoff = min(float(pose_lowpass_hz), 0.45 * log.sample_rate)
        sos_cm = scipy.signal.butter(2, cutoff, fs=log.sample_rate, output="sos")
        q_cm = np.ascontiguousarray(scipy.signal.sosfiltfilt(sos_cm, q_cm, axis=0, padtype="even"))
    return Signals(
        t=log.t,
        fs=log.sample_rate,
        ref=ref,
        ref_vel=vel,
        ref_acc=acc,
        ref_jerk=jerk,
        vel=np.gradient(q_smooth, ts, axis=0),
        q=q,
        q_cm=q_cm,
        q_cm_raw=q_cm_raw,
        f_cmd=_hold_nan(log.f_fb + log.f_ff),
        masses=np.asarray(masses, dtype=np.float64),
        source=log.source,
    )


def coil_frame_position(xy: FloatArray, q_cm: FloatArray) -> tuple[FloatArray, FloatArray]:
    r"""In-plane translator position relative to the coil array (small-angle kinematics).

    :math:`p_T^C = p_M^C + R(\zeta)\, p_T^M \approx (x + x_c - \zeta y,\; y + y_c + \zeta x)`:
    a drift of the coil/metrology pose shifts every coil-fixed effect.
    """
    x, y = xy[..., 0], xy[..., 1]
    return x + q_cm[..., 0] - q_cm[..., 5] * y, y + q_cm[..., 1] + q_cm[..., 5] * x


# --------------------------------------------------------------------------------------
# Basis and loop terms
# --------------------------------------------------------------------------------------


@dataclass
class Basis:
    """Linear-in-parameters form of a candidate for fixed nonlinear parameters.

    ``term = offset + columns @ theta``; ``columns`` is (T, 6, p) (p may be 0), ``offset``
    (T, 6) or None, ``names`` the p linear parameter names.
    """

    columns: FloatArray
    names: list[str]
    offset: FloatArray | None = None

    def __post_init__(self) -> None:
        if self.columns.ndim != 3 or self.columns.shape[1] != 6:
            raise NapasError(f"Basis: columns must be (T, 6, p), got {self.columns.shape}")
        if len(self.names) != self.columns.shape[2]:
            raise NapasError(f"Basis: {self.columns.shape[2]} columns but {len(self.names)} names")

    def evaluate(self, theta: Sequence[float]) -> FloatArray:
        """The term (T x 6) for linear parameters ``theta``."""
        out = np.tensordot(self.columns, np.asarray(theta, dtype=np.float64), axes=([2], [0]))
        if self.offset is not None:
            out = out + self.offset
        return out


@dataclass
class LoopState:
    """The re-simulation's own signals, filled sample by sample (T x 6 each).

    At step ``k`` a measurement term sees ``y[: k + 1]`` and ``vel[: k + 1]``; a force term
    additionally sees ``f_cmd[: k + 1]`` (this sample's commanded wrench).
    """

    y: FloatArray
    vel: FloatArray
    f_cmd: FloatArray
    ts: float


class LoopTerm:
    """A fitted candidate as a plug-in of the re-simulation (:func:`replay.replay`).

    ``enters`` is ``"force"`` or ``"measurement"``. :meth:`prepare` is called once with the
    log's signals; :meth:`step` returns the term's 6-vector at sample ``k``.
    """

    enters: str = "force"
    name: str = "term"

    def prepare(self, signals: Signals) -> None:  # pragma: no cover - default no-op
        return None

    def step(self, k: int, state: LoopState) -> FloatArray:  # pragma: no cover - abstract
        raise NotImplementedError

    def trajectory(
        self, y: FloatArray, vel: FloatArray, f_cmd: FloatArray, index: NDArray[np.int64]
    ) -> FloatArray:
        """The term over a whole (causal) trajectory (n x 6), for batch simulators.

        ``index`` are the log sample numbers of the rows (a window of a longer run).
        Default: :meth:`step` row by row on a :class:`LoopState` of the window.
        """
        state = LoopState(y=y, vel=vel, f_cmd=f_cmd, ts=math.nan)
        return np.stack([self.step(k, state) for k in range(len(y))])


class ExogenousTerm(LoopTerm):
    """A term evaluated along the logged reference/pose once, then added sample by sample."""

    def __init__(self, name: str, enters: str, values: FloatArray) -> None:
        self.name = name
        self.enters = enters
        self.values = np.asarray(values, dtype=np.float64)

    def step(self, k: int, state: LoopState) -> FloatArray:
        return self.values[k]

    def trajectory(
        self, y: FloatArray, vel: FloatArray, f_cmd: FloatArray, index: NDArray[np.int64]
    ) -> FloatArray:
        return self.values[np.clip(index, 0, len(self.values) - 1)]


class _CallableTerm(LoopTerm):
    """A term from a per-sample function and (optionally) a vectorised one."""

    def __init__(self, name: str, enters: str, fn: Any, whole: Any = None) -> None:
        self.name, self.enters, self._fn, self._whole = name, enters, fn, whole

    def step(self, k: int, state: LoopState) -> FloatArray:
        return self._fn(k, state)

    def trajectory(
        self, y: FloatArray, vel: FloatArray, f_cmd: FloatArray, index: NDArray[np.int64]
    ) -> FloatArray:
        if self._whole is None:
            return super().trajectory(y, vel, f_cmd, index)
        return self._whole(y, vel, f_cmd)


# --------------------------------------------------------------------------------------
# Candidate base
# --------------------------------------------------------------------------------------


def _axes(axes: Sequence[str] | str, where: str) -> tuple[int, ...]:
    if isinstance(axes, str):
        axes = [axes]
    out = []
    for a in axes:
        if a not in AXIS_INDEX:
            raise NapasError(f"{where}: unknown axis {a!r}, expected one of {AXES}")
        out.append(AXIS_INDEX[a])
    if not out:
        raise NapasError(f"{where}: needs at least one axis")
    return tuple(out)


def _range(value: Sequence[float], where: str, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise NapasError(f"{where}: {name} must be [low, high], got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise NapasError(f"{where}: {name} must be finite with low < high, got {value!r}")
    return lo, hi


class Candidate:
    """A named physical term with parameters, fitted to a log (see module docstring).

    Class attributes:
        name: the library name (``magnet_pitch_ripple``, ...).
        kind: ``static`` (force from the pose w), ``dynamic`` (force from motion or
            commands) or ``sensor`` (measurement error).
        enters: ``force`` or ``measurement``.
    """

    name: ClassVar[str] = "candidate"
    kind: ClassVar[str] = "static"
    enters: ClassVar[str] = "force"

    def __init__(self, *, enabled: bool = True, name: str | None = None) -> None:
        self.enabled = bool(enabled)
        if name is not None:
            self.name = str(name)  # type: ignore[misc]

    # -- to implement ------------------------------------------------------------------
    def nonlinear_bounds(self) -> dict[str, tuple[float, float]]:
        """Search ranges of the nonlinear parameters (empty: purely linear)."""
        return {}

    def nonlinear_grid(self, name: str) -> FloatArray:
        """Coarse grid for the 1-D search of ``name`` (refined by a bounded search)."""
        lo, hi = self.nonlinear_bounds()[name]
        return np.linspace(lo, hi, 33)

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        """The term's linear basis for fixed nonlinear parameters."""
        raise NotImplementedError

    def parameters(self, theta: Sequence[float], nonlinear: Mapping[str, float]) -> dict:
        """Readable physical parameters from the fitted values."""
        names = self.basis_names(nonlinear)
        out: dict[str, float] = {k: float(v) for k, v in nonlinear.items()}
        out.update({n: float(v) for n, v in zip(names, theta)})
        return out

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return []

    def loop_term(
        self, theta: Sequence[float], nonlinear: Mapping[str, float], signals: Signals
    ) -> LoopTerm:
        """The fitted term as a re-simulation plug-in.

        Default: open-loop injection, the term evaluated along the logged signals. Dynamic
        candidates override this to evaluate on the re-simulation's own state.
        """
        values = self.basis(signals, nonlinear).evaluate(theta)
        return ExogenousTerm(self.name, self.enters, values)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, kind={self.kind!r})"


def _empty_columns(n: int, p: int) -> FloatArray:
    return np.zeros((n, 6, p))


# --------------------------------------------------------------------------------------
# Static candidates (z force from w)
# --------------------------------------------------------------------------------------


class MagnetPitchRipple(Candidate):
    r"""Force ripple periodic in the coil-frame position, pitch estimated from the data.

    .. math::
        F_z = \sum_{h=1}^{H} [a_h \cos hku + b_h \sin hku + c_h \cos hkv + d_h \sin hkv]
              + \sum_{p,r \in \{\cos,\sin\}} e_{pr}\, p(ku)\, r(kv),\qquad k = 2\pi/\lambda

    (u, v) from :func:`coil_frame_position`. The pitch :math:`\lambda` is searched in
    ``pitch_range`` (NAPAS: 2.5-3 cm seen by the coils) unless ``pitch`` is fixed.

    Args:
        pitch: fixed pitch [m], or None to estimate it.
        pitch_range: search range [m].
        harmonics: number of harmonics H in u and v.
        cross_terms: include the four products of the fundamentals.
        axis: the axis the ripple acts on (z).
    """

    name = "magnet_pitch_ripple"
    kind = "static"

    def __init__(
        self,
        *,
        pitch: float | None = None,
        pitch_range: Sequence[float] = (0.015, 0.04),
        harmonics: int = 3,
        cross_terms: bool = True,
        axis: str = "z",
        enabled: bool = True,
        name: str | None = None,
    ) -> None:
        super().__init__(enabled=enabled, name=name)
        where = f"candidate {self.name}"
        self.pitch = None if pitch is None else float(pitch)
        if self.pitch is not None and not self.pitch > 0:
            raise NapasError(f"{where}: pitch must be > 0 m, got {pitch}")
        self.pitch_range = _range(pitch_range, where, "pitch_range")
        if self.pitch_range[0] <= 0:
            raise NapasError(f"{where}: pitch_range must be > 0 m, got {pitch_range}")
        self.harmonics = int(harmonics)
        if self.harmonics < 1:
            raise NapasError(f"{where}: harmonics must be >= 1, got {harmonics}")
        self.cross_terms = bool(cross_terms)
        self.axis = _axes(axis, where)[0]

    def nonlinear_bounds(self) -> dict[str, tuple[float, float]]:
        return {} if self.pitch is not None else {"pitch": self.pitch_range}

    def nonlinear_grid(self, name: str) -> FloatArray:
        lo, hi = self.pitch_range
        # Log spacing: equal steps in spatial frequency resolution per octave.
        return np.geomspace(lo, hi, 49)

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        names = []
        for h in range(1, self.harmonics + 1):
            names += [f"cos_{h}u", f"sin_{h}u", f"cos_{h}v", f"sin_{h}v"]
        if self.cross_terms:
            names += ["cos_u_cos_v", "cos_u_sin_v", "sin_u_cos_v", "sin_u_sin_v"]
        return names

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        pitch = self.pitch if self.pitch is not None else float(nonlinear["pitch"])
        k = 2.0 * math.pi / pitch
        u, v = coil_frame_position(signals.xy, signals.q_cm)
        cols = []
        for h in range(1, self.harmonics + 1):
            cols += [np.cos(h * k * u), np.sin(h * k * u), np.cos(h * k * v), np.sin(h * k * v)]
        if self.cross_terms:
            cu, su, cv, sv = np.cos(k * u), np.sin(k * u), np.cos(k * v), np.sin(k * v)
            cols += [cu * cv, cu * sv, su * cv, su * sv]
        out = _empty_columns(len(signals), len(cols))
        out[:, self.axis, :] = np.stack(cols, axis=1)
        return Basis(out, self.basis_names(nonlinear))

    def parameters(self, theta: Sequence[float], nonlinear: Mapping[str, float]) -> dict:
        params = super().parameters(theta, nonlinear)
        if self.pitch is not None:
            params["pitch"] = self.pitch
        th = np.asarray(theta, dtype=np.float64)
        for h in range(self.harmonics):
            a, b, c, d = th[4 * h : 4 * h + 4]
            params[f"amplitude_{h + 1}_u"] = float(math.hypot(a, b))
            params[f"amplitude_{h + 1}_v"] = float(math.hypot(c, d))
        return params


class FrameCoupling(Candidate):
    r"""z force from the coil/metrology translation: airgap and in-plane offsets.

    .. math:: F_z = k_z z_M^C + k_x x_M^C + k_y y_M^C \quad [\mathrm{N/m}]

    Identifiable only where the pose varies within the log; ``smoothing`` [s] averages
    the pose estimate (moving mean) to reduce its measurement noise before the fit.
    """

    name = "frame_coupling"
    kind = "static"

    def __init__(
        self,
        *,
        smoothing: float = 0.0,
        axis: str = "z",
        enabled: bool = True,
        name: str | None = None,
    ) -> None:
        super().__init__(enabled=enabled, name=name)
        self.smoothing = float(smoothing)
        if not (self.smoothing >= 0 and math.isfinite(self.smoothing)):
            raise NapasError(f"candidate {self.name}: smoothing must be >= 0 s, got {smoothing}")
        self.axis = _axes(axis, f"candidate {self.name}")[0]

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return ["x_stiffness", "y_stiffness", "gap_stiffness"]

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        pose = signals.q_cm[:, :3]
        n_avg = int(round(self.smoothing * signals.fs))
        if n_avg > 1:
            kernel = np.ones(n_avg) / n_avg
            pad = np.pad(pose, ((n_avg // 2, n_avg - 1 - n_avg // 2), (0, 0)), mode="edge")
            pose = np.stack(
                [np.convolve(pad[:, j], kernel, mode="valid") for j in range(3)], axis=1
            )
        out = _empty_columns(len(signals), 3)
        out[:, self.axis, :] = pose
        return Basis(out, self.basis_names(nonlinear))


class TiltTrend(Candidate):
    r"""Linear trend in the coil-frame position from a tilted coil array.

    .. math:: F_z = \theta_u (u - u_0) + \theta_v (v - v_0)
                  + k_g [\psi (u - u_0) - \chi (v - v_0)]

    A tilt changes the airgap linearly over the stroke and the levitation force follows
    through the airgap stiffness :math:`k_g`: :math:`\theta_u = k_g \psi_0`,
    :math:`\theta_v = -k_g \chi_0` [N/m] for the static tilts, and the measured tilt drift
    :math:`\chi, \psi` of the coil/metrology pose adds the last term (``drift_terms``).
    :math:`(u_0, v_0)` is the stroke centre (the sim's stage-range centre). ``intercept``
    adds a free constant (off by default: a constant force is not a tilt, and would compete
    with gain and frame terms for the DC gap).
    """

    name = "tilt_trend"
    kind = "static"

    def __init__(
        self,
        *,
        center: Sequence[float] = (0.055, 0.055),
        drift_terms: bool = True,
        intercept: bool = False,
        axis: str = "z",
        enabled: bool = True,
        name: str | None = None,
    ) -> None:
        super().__init__(enabled=enabled, name=name)
        try:
            self.center = (float(center[0]), float(center[1]))
        except (TypeError, ValueError, IndexError):
            raise NapasError(
                f"candidate {self.name}: center must be [u0, v0] in m, got {center!r}"
            ) from None
        self.drift_terms = bool(drift_terms)
        self.intercept = bool(intercept)
        self.axis = _axes(axis, f"candidate {self.name}")[0]

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        names = ["slope_u", "slope_v"]
        names += ["gap_stiffness"] if self.drift_terms else []
        return names + (["offset"] if self.intercept else [])

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        u, v = coil_frame_position(signals.xy, signals.q_cm)
        du, dv = u - self.center[0], v - self.center[1]
        cols = [du, dv]
        if self.drift_terms:
            cols.append(signals.q_cm[:, 4] * du - signals.q_cm[:, 3] * dv)
        if self.intercept:
            cols.append(np.ones_like(u))
        out = _empty_columns(len(signals), len(cols))
        out[:, self.axis, :] = np.stack(cols, axis=1)
        return Basis(out, self.basis_names(nonlinear))


# --------------------------------------------------------------------------------------
# Dynamic candidates
# --------------------------------------------------------------------------------------


class EddyDamping(Candidate):
    r"""Eddy-current forces from the magnets moving over conductive coil-array parts.

    .. math::
        F_a = -c_a\, \dot q_a \ (a \in \text{axes}), \qquad
        F_z \mathrel{+}= c_L (\dot x^2 + \dot y^2) \ (\text{``lift``})

    damping opposing the velocity [c_a in N s/m] (in-plane drag, and z damping of the
    tracking-error motion) and, for a thin conducting sheet, a lift growing with the
    squared in-plane speed [c_L in N s^2/m^2] (thin-sheet model: drag ``c s``, lift
    ``c s^2 / w`` for speeds s well below the sheet's characteristic speed w). Fitted with
    the velocity of the measured pose (:attr:`Signals.vel`: the z damping acts on the
    tracking-error motion, which the reference lacks); re-simulated with the sim's own.
    """

    name = "eddy_damping"
    kind = "dynamic"

    def __init__(
        self,
        *,
        axes: Sequence[str] = ("x", "y", "z"),
        lift: bool = True,
        enabled: bool = True,
        name: str | None = None,
    ) -> None:
        super().__init__(enabled=enabled, name=name)
        self.axes = _axes(axes, f"candidate {self.name}")
        self.lift = bool(lift)

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        names = [f"damping_{AXES[a]}" for a in self.axes]
        return names + (["lift_z"] if self.lift else [])

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        vel = signals.vel if signals.vel is not None else signals.ref_vel
        p = len(self.axes) + int(self.lift)
        out = _empty_columns(len(signals), p)
        for i, a in enumerate(self.axes):
            out[:, a, i] = -vel[:, a]
        if self.lift:
            out[:, 2, p - 1] = vel[:, 0] ** 2 + vel[:, 1] ** 2
        return Basis(out, self.basis_names(nonlinear))

    def loop_term(
        self, theta: Sequence[float], nonlinear: Mapping[str, float], signals: Signals
    ) -> LoopTerm:
        th = np.asarray(theta, dtype=np.float64)
        c = np.zeros(6)
        c[list(self.axes)] = th[: len(self.axes)]
        lift = float(th[-1]) if self.lift else 0.0
        ez = np.zeros(6)
        ez[2] = 1.0

        def step(k: int, st: LoopState) -> FloatArray:
            v = st.vel[k]
            return -c * v + lift * (v[0] ** 2 + v[1] ** 2) * ez

        def whole(y: FloatArray, v: FloatArray, f: FloatArray) -> FloatArray:
            return -c * v + lift * (v[:, :1] ** 2 + v[:, 1:2] ** 2) * ez

        return _CallableTerm(self.name, "force", step, whole)


class ForceCrosstalk(Candidate):
    r"""Force crosstalk: a force on ``targets`` proportional to the commanded ``sources``.

    .. math:: F_z = \kappa_x F_{x,\mathrm{cmd}} + \kappa_y F_{y,\mathrm{cmd}}
       \quad (F_\mathrm{cmd} = f_{fb} + f_{ff}, \kappa \text{ dimensionless})

    e.g. commutation imperfection that leaks in-plane force into z.
    """

    name = "force_crosstalk"
    kind = "dynamic"

    def __init__(
        self,
        *,
        targets: Sequence[str] = ("z",),
        sources: Sequence[str] = ("x", "y"),
        enabled: bool = True,
        name: str | None = None,
    ) -> None:
        super().__init__(enabled=enabled, name=name)
        where = f"candidate {self.name}"
        self.targets = _axes(targets, where)
        self.sources = _axes(sources, where)
        if set(self.targets) & set(self.sources):
            raise NapasError(f"{where}: targets and sources must differ")

    def _pairs(self) -> list[tuple[int, int]]:
        return [(t, s) for t in self.targets for s in self.sources]

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return [f"{AXES[t]}_from_{AXES[s]}" for t, s in self._pairs()]

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        pairs = self._pairs()
        out = _empty_columns(len(signals), len(pairs))
        for i, (t, s) in enumerate(pairs):
            out[:, t, i] = signals.f_cmd[:, s]
        return Basis(out, self.basis_names(nonlinear))

    def loop_term(
        self, theta: Sequence[float], nonlinear: Mapping[str, float], signals: Signals
    ) -> LoopTerm:
        matrix = np.zeros((6, 6))
        for (t, s), value in zip(self._pairs(), theta):
            matrix[t, s] = value
        return _CallableTerm(
            self.name, "force", lambda k, st: matrix @ st.f_cmd[k], lambda y, v, f: f @ matrix.T
        )


def _delayed(history: FloatArray, k: int, delay_samples: float) -> FloatArray:
    """``history`` at fractional sample ``k - delay_samples`` by linear interpolation.

    Before the first sample the first sample is held (the log starts at rest).
    """
    pos = k - delay_samples
    if pos <= 0:
        return history[0]
    i = int(math.floor(pos))
    frac = pos - i
    if frac == 0.0:
        return history[i]
    return (1.0 - frac) * history[i] + frac * history[i + 1]


def _delay_signal(f: FloatArray, delay_samples: float) -> FloatArray:
    """``f`` (n x 6) delayed by a fractional number of samples (linear interpolation).

    ``f[k - d]`` with ``d = n0 + frac``: ``(1 - frac) f[k - n0] + frac f[k - n0 - 1]``;
    before the first sample the first sample is held (at rest).
    """
    n = len(f)
    whole = int(math.floor(delay_samples))
    frac = delay_samples - whole
    k = np.arange(n)
    late = f[np.clip(k - whole, 0, n - 1)]
    later = f[np.clip(k - whole - 1, 0, n - 1)]
    return (1.0 - frac) * late + frac * later


class ActuatorDelay(Candidate):
    r"""Actuator / computation delay on the whole commanded wrench.

    .. math:: F_\mathrm{applied}(t) = F_\mathrm{cmd}(t - \tau),\quad
        \Delta F = F_\mathrm{cmd}(t - \tau) - F_\mathrm{cmd}(t)

    A fixed offset (gain 1) for a given delay; :math:`\tau` is found by a bounded 1-D
    search in ``delay_range`` [s]. Fractional delays use linear interpolation between
    samples.
    """

    name = "actuator_delay"
    kind = "dynamic"

    def __init__(
        self,
        *,
        delay_range: Sequence[float] = (0.0, 0.005),
        axes: Sequence[str] = AXES,
        enabled: bool = True,
        name: str | None = None,
    ) -> None:
        super().__init__(enabled=enabled, name=name)
        where = f"candidate {self.name}"
        self.delay_range = _range(delay_range, where, "delay_range")
        if self.delay_range[0] < 0:
            raise NapasError(f"{where}: delay_range must be >= 0 s, got {delay_range}")
        self.axes = _axes(axes, where)

    def nonlinear_bounds(self) -> dict[str, tuple[float, float]]:
        return {"delay": self.delay_range}

    def nonlinear_grid(self, name: str) -> FloatArray:
        return np.linspace(*self.delay_range, 41)

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        f = signals.f_cmd
        n = len(f)
        delayed = _delay_signal(f, float(nonlinear["delay"]) * signals.fs)
        offset = np.zeros_like(f)
        axes = list(self.axes)
        offset[:, axes] = delayed[:, axes] - f[:, axes]
        return Basis(_empty_columns(n, 0), [], offset)

    def loop_term(
        self, theta: Sequence[float], nonlinear: Mapping[str, float], signals: Signals
    ) -> LoopTerm:
        d = float(nonlinear["delay"]) * signals.fs
        mask = np.zeros(6)
        mask[list(self.axes)] = 1.0

        def step(k: int, st: LoopState) -> FloatArray:
            return mask * (_delayed(st.f_cmd, k, d) - st.f_cmd[k])

        def whole(y: FloatArray, v: FloatArray, f: FloatArray) -> FloatArray:
            return mask * (_delay_signal(f, d) - f)

        return _CallableTerm(self.name, "force", step, whole)


class GainError(Candidate):
    r"""Actuator gain error on the commanded wrench of ``axes`` (default z).

    .. math:: F_{a,\mathrm{applied}} = (1 + \varepsilon_a) F_{a,\mathrm{cmd}},\quad
        \Delta F_a = \varepsilon_a F_{a,\mathrm{cmd}}

    On z the command carries the gravity compensation m g, so a gain error shows mostly
    as a constant force gap (held by the integrator, invisible in the tracking error).
    """

    name = "gain_error"
    kind = "dynamic"

    def __init__(
        self,
        *,
        axes: Sequence[str] = ("z",),
        enabled: bool = True,
        name: str | None = None,
    ) -> None:
        super().__init__(enabled=enabled, name=name)
        self.axes = _axes(axes, f"candidate {self.name}")

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        return [f"gain_error_{AXES[a]}" for a in self.axes]

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        out = _empty_columns(len(signals), len(self.axes))
        for i, a in enumerate(self.axes):
            out[:, a, i] = signals.f_cmd[:, a]
        return Basis(out, self.basis_names(nonlinear))

    def loop_term(
        self, theta: Sequence[float], nonlinear: Mapping[str, float], signals: Signals
    ) -> LoopTerm:
        eps = np.zeros(6)
        eps[list(self.axes)] = theta
        return _CallableTerm(
            self.name, "force", lambda k, st: eps * st.f_cmd[k], lambda y, v, f: eps * f
        )


# --------------------------------------------------------------------------------------
# Sensor candidate
# --------------------------------------------------------------------------------------


class SensorPeriodicError(Candidate):
    r"""Periodic position-measurement error (interferometer nonlinearity).

    .. math:: s_a = \sum_{h=1}^{H} \alpha_{ab,h} \cos(2\pi h\, q_b / \lambda)
                  + \beta_{ab,h} \sin(2\pi h\, q_b / \lambda)

    an error on the measured axis ``a``, periodic in the position ``q_b`` of a source axis
    ``b`` with the interferometer's period :math:`\lambda` (He-Ne: lambda/2 = 316.4 nm for a
    single pass, lambda/4 for a double pass). ``pairs`` lists the (measured, source) axes,
    by default the folded z beam z <- x, z <- y (its optical path changes with the in-plane
    motion). The source position is the measured one low-passed (zero phase) at
    ``source_lowpass_hz``: the stage's true motion lies well below it while the white
    sensor noise (5 nm = 0.1 rad of phase at 316 nm) is cut by ~3x; for a direct pair
    (x <- x) it also keeps the regression off the very noise that is in the gap.

    It enters as a *measurement*, not a force: its equivalent force is
    :math:`m_a \ddot s_a`. At scan speeds it runs far above Nyquist, so the phase must come
    from the *measured* source position (nanometre-accurate), not from the reference;
    re-simulation injects it along the logged positions for the same reason. The period
    must be known (sub-ppm over a stroke of 10^5 periods); set ``period`` to your sensor's,
    or ``period: null`` with ``period_range`` for a coarse (mm-scale encoder) search.
    """

    name = "sensor_periodic_error"
    kind = "sensor"
    enters = "measurement"

    def __init__(
        self,
        *,
        pairs: Sequence[Sequence[str]] = (("z", "x"), ("z", "y")),
        period: float | None = 316.4e-9,
        period_range: Sequence[float] = (0.5e-3, 5e-3),
        harmonics: int = 2,
        source_lowpass_hz: float = 100.0,
        enabled: bool = True,
        name: str | None = None,
    ) -> None:
        super().__init__(enabled=enabled, name=name)
        where = f"candidate {self.name}"
        self.source_lowpass_hz = float(source_lowpass_hz)
        try:
            self.pairs = [(_axes(m, where)[0], _axes(src, where)[0]) for m, src in pairs]
        except (TypeError, ValueError):
            raise NapasError(
                f"{where}: pairs must be [[measured_axis, source_axis], ...], got {pairs!r}"
            ) from None
        if not self.pairs:
            raise NapasError(f"{where}: pairs must not be empty")
        self.period = None if period is None else float(period)
        if self.period is not None and not self.period > 0:
            raise NapasError(f"{where}: period must be > 0 m, got {period}")
        self.period_range = _range(period_range, where, "period_range")
        if self.period_range[0] <= 0:
            raise NapasError(f"{where}: period_range must be > 0 m, got {period_range}")
        self.harmonics = int(harmonics)
        if self.harmonics < 1:
            raise NapasError(f"{where}: harmonics must be >= 1, got {harmonics}")

    def nonlinear_bounds(self) -> dict[str, tuple[float, float]]:
        return {} if self.period is not None else {"period": self.period_range}

    def nonlinear_grid(self, name: str) -> FloatArray:
        return np.geomspace(*self.period_range, 49)

    def basis_names(self, nonlinear: Mapping[str, float]) -> list[str]:
        names = []
        for a, b in self.pairs:
            for h in range(1, self.harmonics + 1):
                names += [f"cos_{h}_{AXES[a]}_from_{AXES[b]}", f"sin_{h}_{AXES[a]}_from_{AXES[b]}"]
        return names

    def _period(self, nonlinear: Mapping[str, float]) -> float:
        return self.period if self.period is not None else float(nonlinear["period"])

    def basis(self, signals: Signals, nonlinear: Mapping[str, float]) -> Basis:
        k = 2.0 * math.pi / self._period(nonlinear)
        out = _empty_columns(len(signals), len(self.pairs) * 2 * self.harmonics)
        col = 0
        for a, b in self.pairs:
            source = signals.q[:, b]
            if self.source_lowpass_hz > 0:
                import scipy.signal

                cutoff = min(self.source_lowpass_hz, 0.45 * signals.fs)
                sos = scipy.signal.butter(4, cutoff, fs=signals.fs, output="sos")
                source = scipy.signal.sosfiltfilt(sos, source, padtype="even")
            # Reduce the phase modulo one period in float64 before the trig functions.
            p = np.mod(source, self._period(nonlinear))
            for h in range(1, self.harmonics + 1):
                out[:, a, col] = np.cos(h * k * p)
                out[:, a, col + 1] = np.sin(h * k * p)
                col += 2
        return Basis(out, self.basis_names(nonlinear))

    def parameters(self, theta: Sequence[float], nonlinear: Mapping[str, float]) -> dict:
        params = super().parameters(theta, nonlinear)
        params["period"] = self._period(nonlinear)
        th = np.asarray(theta, dtype=np.float64).reshape(len(self.pairs), self.harmonics, 2)
        for i, (a, b) in enumerate(self.pairs):
            for h in range(self.harmonics):
                params[f"amplitude_{h + 1}_{AXES[a]}_from_{AXES[b]}"] = float(np.hypot(*th[i, h]))
        return params


# --------------------------------------------------------------------------------------
# Library construction
# --------------------------------------------------------------------------------------

#: The built-in library, in report order.
BUILTIN: dict[str, type[Candidate]] = {
    cls.name: cls
    for cls in (
        MagnetPitchRipple,
        FrameCoupling,
        TiltTrend,
        EddyDamping,
        ForceCrosstalk,
        ActuatorDelay,
        GainError,
        SensorPeriodicError,
    )
}


def default_candidates() -> list[Candidate]:
    """The built-in library with default settings."""
    return [cls() for cls in BUILTIN.values()]


def build_candidates(cfg: Mapping[str, Any] | None) -> list[Candidate]:
    """Candidates from the ``gap.candidates`` config: ``name -> {_target_, enabled, ...}``.

    ``_target_`` names any :class:`Candidate` subclass (a user's own included); an entry
    without ``_target_`` must be a built-in name. ``null`` or ``enabled: false`` drops it.
    """
    if cfg is None:
        return default_candidates()
    from omegaconf import DictConfig, OmegaConf

    items = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    out: list[Candidate] = []
    for name, spec in dict(items).items():
        if spec is None:
            continue
        if not isinstance(spec, Mapping):
            raise NapasError(f"gap.candidates.{name}: expected a mapping, got {spec!r}")
        spec = dict(spec)
        if not spec.get("enabled", True):
            continue
        target = spec.pop("_target_", None)
        try:
            if target is None:
                if name not in BUILTIN:
                    raise NapasError(
                        f"gap.candidates.{name}: no _target_ and not a built-in "
                        f"({', '.join(BUILTIN)})"
                    )
                cand = BUILTIN[name](**spec)
            else:
                from hydra.utils import get_class

                cls = get_class(str(target))
                if not (isinstance(cls, type) and issubclass(cls, Candidate)):
                    raise NapasError(
                        f"gap.candidates.{name}: _target_ {target} is not a "
                        "napas_gpt.gap.candidates.Candidate subclass"
                    )
                cand = cls(**spec)
        except NapasError:
            raise
        except TypeError as err:
            raise NapasError(f"gap.candidates.{name}: bad parameters: {err}") from None
        except Exception as err:  # import errors from hydra come wrapped in long chains
            msg = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise NapasError(f"gap.candidates.{name}: cannot build {target}: {msg}") from None
        if cand.name != name and target is not None and type(cand).name == cand.name:
            # A user's class listed under its own key: the key names it in the report.
            cand.name = name  # type: ignore[misc]
        out.append(cand)
    names = [c.name for c in out]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise NapasError(f"gap.candidates: duplicate candidate names {dupes}")
    if not out:
        raise NapasError("gap.candidates: no candidate enabled")
    return out


@dataclass
class FittedCandidate:
    """A candidate with its fitted linear and nonlinear parameters."""

    candidate: Candidate
    theta: FloatArray
    nonlinear: dict[str, float] = field(default_factory=dict)
    #: Standard errors of ``theta`` (same order), None if not computed.
    theta_std: FloatArray | None = None

    @property
    def name(self) -> str:
        return self.candidate.name

    def parameters(self) -> dict[str, float]:
        return self.candidate.parameters(self.theta, self.nonlinear)

    def parameter_std(self) -> dict[str, float]:
        """Standard error of each linear parameter, by its basis name ({} if unknown)."""
        if self.theta_std is None:
            return {}
        names = self.candidate.basis_names(self.nonlinear)
        return {n: float(v) for n, v in zip(names, self.theta_std)}

    def loop_term(self, signals: Signals) -> LoopTerm:
        term = self.candidate.loop_term(self.theta, self.nonlinear, signals)
        term.prepare(signals)
        return term
