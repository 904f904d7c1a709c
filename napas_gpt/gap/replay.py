r"""Sim side of the gap: replay a log through the nominal model, and the gap itself.

The nominal model (:class:`SimModel`) is what the sim knows: the rigid body (per-axis mass
or inertia, :math:`P(s) = 1/(m s^2)` after decoupling, exact zero-order-hold discretisation),
the feedback controller, the logged feedforward, and what has been learned so far -- a
static disturbance model :math:`\hat d(w)` (the GP) as a z plant force. Per sample ``k``::

    q_k   = y_k + s_k                         measured pose (s: measurement terms)
    u_k   = C(z) (r_k - q_k)                  feedback wrench, controller state space
    F_k   = u_k + f_ff,k + d_hat(w_k) + sum(force terms) - m g e_z
    y_k+1 = y_k + Ts v_k + Ts^2 / (2m) F_k,   v_k+1 = v_k + Ts / m F_k

started at equilibrium on the first reference sample (controller integrator preloaded with
the force that holds the stage), with the log's reference, feedforward and coil/metrology
pose as exogenous inputs.

The gap
-------
Real minus sim, as a tracking error :math:`\Delta e = e_\mathrm{real} - e_\mathrm{sim}` and as
an *equivalent disturbance force*: the input force that, added to the sim, reproduces the
gap, :math:`f_\mathrm{eq} = PS^{-1}(-\Delta e)`. Because :math:`PS^{-1} = P^{-1} + C`, it is
computed stably from the plant/controller relation

.. math::
    A f_\mathrm{eq} = m\, D_2 \Delta q - A\, (\Delta f_{fb} + \Delta f_{ff}),\qquad
    D_2 = \frac{(1 - z^{-1})^2}{T_s^2},\quad A = z^{-1}\frac{1 + z^{-1}}{2}

(:math:`\Delta q = q_\mathrm{real} - q_\mathrm{sim}`). This is exact for the ZOH plant:
:math:`y_k - 2 y_{k-1} + y_{k-2} = \frac{T_s^2}{2m}(F_{k-1} + F_{k-2})`. The non-causal,
marginally stable :math:`P^{-1}` is never formed: :math:`C(\Delta q)` is taken as the logged
feedback-force gap, which also stays right when the real controller started with a
wound-up integrator (a log cut from a running machine). The result is the equivalent force
seen through the ZOH average :math:`A` (1.5 samples late, zero at Nyquist); the attribution
passes every candidate through the same :math:`A`, so the fit is exact. A measurement term
:math:`s` shows up as :math:`m D_2 s` (:func:`measurement_to_force`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.log import LOG_CHANNELS, ClosedLoopLog, nan_segments
from napas_gpt.errors import NapasError
from napas_gpt.gap.candidates import (
    ExogenousTerm,
    LoopState,
    LoopTerm,
    Signals,
    _hold_nan,
    signals_from_log,
)
from napas_gpt.sim.control import StageController, design_controller

FloatArray = NDArray[np.float64]
StaticModel = Callable[[FloatArray], FloatArray]

__all__ = [
    "CONTROLLER_KEYS",
    "Gap",
    "SimModel",
    "SimTrace",
    "build_sim_model",
    "check_log",
    "compute_gap",
    "controller_config",
    "force_to_gap_domain",
    "mass_second_difference",
    "measurement_to_force",
    "replay",
    "static_model_from_predictor",
    "zoh_average",
]

#: Controller settings compared between a log's ``meta.controller`` and the sim.
CONTROLLER_KEYS = (
    "bandwidth_hz",
    "fs",
    "integrator_ratio",
    "lead_ratio",
    "lowpass_ratio",
    "lowpass_damping",
    "masses",
)
_RULES = ("integrator_ratio", "lead_ratio", "lowpass_ratio", "lowpass_damping")


# --------------------------------------------------------------------------------------
# Discrete operators
# --------------------------------------------------------------------------------------


def zoh_average(x: FloatArray) -> FloatArray:
    """``A x``: ``(x[k-1] + x[k-2]) / 2`` along axis 0 (NaN for k < 2)."""
    x = np.asarray(x, dtype=np.float64)
    out = np.full_like(x, np.nan)
    out[2:] = 0.5 * (x[1:-1] + x[:-2])
    return out


def mass_second_difference(x: FloatArray, masses: Sequence[float], ts: float) -> FloatArray:
    """``m D2 x``: ``m (x[k] - 2 x[k-1] + x[k-2]) / Ts^2`` along axis 0, axis 1 = the 6 axes.

    Extra trailing dimensions (candidate basis columns) broadcast.
    """
    x = np.asarray(x, dtype=np.float64)
    m = np.asarray(masses, dtype=np.float64).reshape((1, 6) + (1,) * (x.ndim - 2))
    out = np.full_like(x, np.nan)
    out[2:] = m * (x[2:] - 2.0 * x[1:-1] + x[:-2]) / ts**2
    return out


def measurement_to_force(s: FloatArray, masses: Sequence[float], ts: float) -> FloatArray:
    """Equivalent force of a measurement error ``s`` in the log's gap: ``m D2 s``.

    With ``q = y + s`` the loop is driven by ``-s`` through the controller; in the
    equivalent-force relation ``m D2 q - A f_cmd = A d + m D2 s`` it appears as ``m D2 s``.
    """
    return mass_second_difference(s, masses, ts)


def force_to_gap_domain(
    term: FloatArray, enters: str, masses: Sequence[float], ts: float
) -> FloatArray:
    """Map a candidate term (force or measurement error) to the equivalent-force domain."""
    if enters == "force":
        return zoh_average(term)
    if enters == "measurement":
        return measurement_to_force(term, masses, ts)
    raise NapasError(f"candidate term enters {enters!r}; expected 'force' or 'measurement'")


# --------------------------------------------------------------------------------------
# The nominal model
# --------------------------------------------------------------------------------------


def controller_config(controller: StageController) -> dict[str, Any]:
    """The controller's settings in the ``meta.controller`` vocabulary."""
    axis = controller.axes[0]
    return {
        "bandwidth_hz": axis.bandwidth_hz,
        "fs": controller.fs,
        "integrator_ratio": axis.integrator_ratio,
        "lead_ratio": axis.lead_ratio,
        "lowpass_ratio": axis.lowpass_ratio,
        "lowpass_damping": axis.lowpass_damping,
        "masses": list(controller.masses),
    }


@dataclass
class SimModel:
    """The sim's current model of the stage (see module docstring).

    Attributes:
        controller: the feedback controller (six decoupled axes).
        masses: plant mass / inertia per axis [kg, kg m^2].
        gravity: [m/s^2] (z up).
        static_model: learned static z disturbance ``w (T x 8) -> F_z (T,)`` [N], or None.
        static_name: where the static model came from (for the report).
        notes: how the model was matched to the log (controller source, ...).
    """

    controller: StageController
    masses: FloatArray
    gravity: float = 9.81
    static_model: StaticModel | None = None
    static_name: str = "none"
    notes: list[str] = field(default_factory=list)

    @property
    def fs(self) -> float:
        return self.controller.fs

    @property
    def gravity_wrench(self) -> FloatArray:
        g = np.zeros(6)
        g[2] = self.masses[2] * self.gravity
        return g


def static_model_from_predictor(path: str) -> StaticModel:
    """Wrap an exported GP predictor file (any :func:`load_predictor` format)."""
    from napas_gpt.export.torch_export import load_predictor

    predictor = load_predictor(path)

    def model(w: FloatArray) -> FloatArray:
        return np.asarray(predictor.predict(np.asarray(w, dtype=np.float64)), dtype=np.float64)

    return model


def _log_controller(log: ClosedLoopLog) -> dict[str, Any] | None:
    ctrl = log.meta.get("controller")
    if isinstance(ctrl, str):
        try:
            ctrl = json.loads(ctrl)
        except json.JSONDecodeError:
            return None
    return dict(ctrl) if isinstance(ctrl, Mapping) else None


def _differences(log_ctrl: Mapping[str, Any], sim_ctrl: Mapping[str, Any]) -> list[str]:
    diffs = []
    for key in CONTROLLER_KEYS:
        if key not in log_ctrl:
            continue
        a, b = log_ctrl[key], sim_ctrl[key]
        try:
            va = np.asarray(a, dtype=np.float64).reshape(-1)
            vb = np.asarray(b, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            diffs.append(f"{key}: log {a!r} vs sim {b!r}")
            continue
        # A per-axis list with equal entries matches a scalar setting.
        if va.size == 1 or vb.size == 1:
            same = bool(np.allclose(va, vb, rtol=1e-6, atol=0.0))
        else:
            same = va.shape == vb.shape and bool(np.allclose(va, vb, rtol=1e-6, atol=0.0))
        if not same:
            diffs.append(f"{key}: log {a} vs sim {b}")
    return diffs


def build_sim_model(
    cfg: Mapping[str, Any],
    log: ClosedLoopLog,
    static_model: StaticModel | None = None,
) -> SimModel:
    """The nominal model from the ``gap.sim`` config, checked against ``log``.

    * ``fs``: the sim's sample rate [Hz]; null follows the log. A log at another rate is an
      error (the controller and the ZOH plant are discrete at the control rate; a decimated
      log cannot be replayed).
    * ``controller``: ``bandwidth_hz`` and design rules; ``controller_mismatch`` decides
      what happens when ``meta.controller`` of the log differs on a compared key
      (:data:`CONTROLLER_KEYS`): ``error`` (default) or ``use_log`` (rebuild the sim's
      controller from the log's settings, noted in the report). Keys the log does not
      carry are not compared; a log without ``meta.controller`` is assumed to match.
    * ``masses``, ``gravity``: the rigid body.
    * ``predictor``: path of an exported GP predictor used as the learned static plant
      term (``static_model`` given programmatically takes precedence).
    """
    where = f"{log.source}"
    fs_cfg = cfg.get("fs")
    fs_log = log.sample_rate
    if fs_cfg is not None and not math.isclose(float(fs_cfg), fs_log, rel_tol=1e-9):
        raise NapasError(
            f"{where}: sample_rate {fs_log:g} Hz differs from the sim's {float(fs_cfg):g} Hz "
            f"(gap.sim.fs); the replay runs the controller at the log's rate, so set "
            f"gap.sim.fs={fs_log:g} if the controller ran at that rate (decimated logs cannot "
            "be replayed), or gap.sim.fs=null to follow the log"
        )
    masses = tuple(float(m) for m in (cfg.get("masses") or NAPAS_MASSES))
    if len(masses) != 6 or not all(m > 0 for m in masses):
        raise NapasError(f"gap.sim.masses must be 6 positive values, got {masses}")
    ctrl_cfg = dict(cfg.get("controller") or {})
    unknown = sorted(set(ctrl_cfg) - {"bandwidth_hz", *_RULES})
    if unknown:
        raise NapasError(f"gap.sim.controller: unknown key(s) {unknown}")
    sim_ctrl: dict[str, Any] = {
        "bandwidth_hz": float(ctrl_cfg.get("bandwidth_hz", 9.5)),
        **{k: float(ctrl_cfg[k]) for k in _RULES if k in ctrl_cfg},
    }
    notes: list[str] = []
    controller = design_controller(
        sim_ctrl["bandwidth_hz"],
        fs_log,
        masses,
        **{k: v for k, v in sim_ctrl.items() if k in _RULES},
    )
    full_sim = controller_config(controller)
    log_ctrl = _log_controller(log)
    mismatch = str(cfg.get("controller_mismatch", "error"))
    if mismatch not in ("error", "use_log"):
        raise NapasError(
            f"gap.sim.controller_mismatch must be 'error' or 'use_log', got {mismatch!r}"
        )
    if log_ctrl is None:
        notes.append("log has no meta.controller: assumed to match the sim's controller")
    else:
        diffs = _differences(log_ctrl, full_sim)
        if diffs:
            if mismatch == "error":
                raise NapasError(
                    f"{where}: log was made with another controller ({'; '.join(diffs)}); "
                    "set gap.sim.controller to the log's settings or "
                    "gap.sim.controller_mismatch=use_log"
                )
            bandwidth = np.asarray(
                log_ctrl.get("bandwidth_hz", sim_ctrl["bandwidth_hz"]), dtype=np.float64
            ).reshape(-1)
            if not np.allclose(bandwidth, bandwidth[0], rtol=1e-9):
                raise NapasError(
                    f"{where}: meta.controller has per-axis bandwidths {bandwidth.tolist()}; "
                    "gap.sim.controller_mismatch=use_log rebuilds equal-bandwidth designs only"
                )
            try:
                controller = design_controller(
                    float(bandwidth[0]),
                    fs_log,
                    tuple(float(m) for m in log_ctrl.get("masses", masses)),
                    **{k: float(log_ctrl[k]) for k in _RULES if k in log_ctrl},
                )
            except NapasError as err:
                raise NapasError(f"{where}: meta.controller cannot be rebuilt: {err}") from None
            notes.append(f"controller rebuilt from the log's meta.controller ({'; '.join(diffs)})")
    predictor = cfg.get("predictor")
    static_name = "none"
    if static_model is not None:
        static_name = getattr(static_model, "__name__", "given")
    elif predictor:
        static_model = static_model_from_predictor(str(predictor))
        static_name = str(predictor)
    return SimModel(
        controller=controller,
        masses=np.asarray(masses, dtype=np.float64),
        gravity=float(cfg.get("gravity", 9.81)),
        static_model=static_model,
        static_name=static_name,
        notes=notes,
    )


def check_log(log: ClosedLoopLog) -> None:
    """Checks beyond the log format: finite time, enough finite samples per channel."""
    for name in LOG_CHANNELS[1:]:
        a = getattr(log, name)
        if not np.isfinite(a).any(axis=1).any():
            raise NapasError(f"{log.source}: channel '{name}' has no finite sample")
    bad = sum(stop - start for start, stop in nan_segments(log))
    if bad > 0.5 * len(log):
        raise NapasError(
            f"{log.source}: {bad} of {len(log)} samples have NaN channels (> 50 %); "
            "too little data to diagnose"
        )


# --------------------------------------------------------------------------------------
# Replay
# --------------------------------------------------------------------------------------


@dataclass
class SimTrace:
    """One replay's signals (T x 6): measured pose ``q``, true pose ``y``, wrenches."""

    q: FloatArray
    y: FloatArray
    f_fb: FloatArray
    f_ff: FloatArray
    static: FloatArray
    terms: list[str]

    @property
    def f_cmd(self) -> FloatArray:
        return self.f_fb + self.f_ff


def _integrator_states(controller: StageController) -> list[FloatArray]:
    """Per axis, the DF2T state direction of the integrator mode, scaled to output 1.

    At rest (zero error) the controller keeps ``x = A x`` and outputs ``C x``; the only
    such state is the eigenvector of the pole at z = 1 (the Tustin integrator).
    """
    out = []
    for axis in controller.axes:
        a, _, c, _ = axis.state_space()
        _, _, vh = np.linalg.svd(a - np.eye(a.shape[0]))
        v = vh[-1]
        out.append(v / float(c[0] @ v))
    return out


def replay(
    log: ClosedLoopLog,
    model: SimModel,
    terms: Sequence[LoopTerm] = (),
    signals: Signals | None = None,
) -> SimTrace:
    """Replay ``log``'s reference, feedforward and pose through ``model`` (+ ``terms``).

    ``terms`` are fitted candidates as plug-ins (:meth:`FittedCandidate.loop_term`):
    force terms add to the plant input, measurement terms to the measured pose. Across a
    NaN segment the sim is fed the last valid input (it must keep running); those samples
    are excluded from every statistic downstream.
    """
    if signals is None:
        signals = signals_from_log(log, model.masses)
    n = len(log)
    ts = 1.0 / log.sample_rate
    m = model.masses
    ref = signals.ref
    f_ff = _hold_nan(log.f_ff)
    static = np.zeros((n, 6))
    if model.static_model is not None:
        values = np.asarray(model.static_model(signals.w), dtype=np.float64).reshape(-1)
        if values.shape[0] != n:
            raise NapasError(
                f"static model ({model.static_name}) returned {values.shape[0]} values for "
                f"{n} samples"
            )
        if not np.all(np.isfinite(values)):
            raise NapasError(f"static model ({model.static_name}) returned non-finite values")
        static[:, 2] = values
    gravity = model.gravity_wrench

    force_terms = [t for t in terms if t.enters == "force"]
    meas_terms = [t for t in terms if t.enters == "measurement"]
    for t in terms:
        if t.enters not in ("force", "measurement"):
            raise NapasError(f"loop term {t.name}: enters must be 'force' or 'measurement'")
    # Exogenous force terms are summed up front: the per-sample loop stays lean.
    exo = sum((t.values for t in force_terms if isinstance(t, ExogenousTerm)), np.zeros((n, 6)))
    dyn_force = [t for t in force_terms if not isinstance(t, ExogenousTerm)]

    a_c, b_c, c_c, d_c = model.controller.state_space()
    d_diag = np.diag(d_c).copy()
    y = np.zeros((n, 6))
    vel = np.zeros((n, 6))
    f_cmd = np.zeros((n, 6))
    f_fb = np.zeros((n, 6))
    q = np.zeros((n, 6))
    state = LoopState(y=y, vel=vel, f_cmd=f_cmd, ts=ts)

    # Equilibrium start: measured pose on the reference, plant force balancing gravity.
    y[0] = ref[0]
    vel[0] = signals.ref_vel[0]
    for _ in range(3):
        s0 = sum((t.step(0, state) for t in meas_terms), np.zeros(6))
        y[0] = ref[0] - s0
    u0 = gravity - f_ff[0] - static[0] - exo[0]
    for _ in range(5):  # fixed point for command-dependent terms (gain error, ...)
        f_cmd[0] = u0 + f_ff[0]
        extra = sum((t.step(0, state) for t in dyn_force), np.zeros(6))
        u0 = gravity - f_ff[0] - static[0] - exo[0] - extra
    blocks = _integrator_states(model.controller)
    order = [len(b) for b in blocks]
    x = np.concatenate([b * u0[i] for i, b in enumerate(blocks)])
    assert x.shape[0] == sum(order)

    half_ts2 = 0.5 * ts**2 / m
    ts_m = ts / m
    plant_offset = f_ff + static + exo - gravity
    for k in range(n):
        meas = y[k]
        if meas_terms:
            for t in meas_terms:
                meas = meas + t.step(k, state)
        q[k] = meas
        e = ref[k] - meas
        u = c_c @ x + d_diag * e
        x = a_c @ x + b_c @ e
        f_fb[k] = u
        f_cmd[k] = u + f_ff[k]
        force = u + plant_offset[k]
        for t in dyn_force:
            force = force + t.step(k, state)
        if k + 1 < n:
            y[k + 1] = y[k] + ts * vel[k] + half_ts2 * force
            vel[k + 1] = vel[k] + ts_m * force
    return SimTrace(
        q=q,
        y=y,
        f_fb=f_fb,
        f_ff=f_ff,
        static=static,
        terms=[t.name for t in terms],
    )


# --------------------------------------------------------------------------------------
# The gap
# --------------------------------------------------------------------------------------


@dataclass
class Gap:
    """Real minus sim for one log.

    Attributes:
        error: tracking-error gap e_real - e_sim (T x 6) [m, rad].
        force: equivalent disturbance force A f_eq (T x 6) [N, N m] (module docstring).
        valid: samples where every real channel (and the D2 / A stencil) is finite (T,).
        nan_segments: the log's NaN segments [start, stop).
    """

    error: FloatArray
    force: FloatArray
    valid: NDArray[np.bool_]
    nan_segments: list[tuple[int, int]]


def compute_gap(log: ClosedLoopLog, trace: SimTrace, masses: Sequence[float]) -> Gap:
    """Error gap and equivalent force of ``log`` against a replay ``trace``."""
    ts = 1.0 / log.sample_rate
    dq = log.q - trace.q
    df = (log.f_fb + log.f_ff) - (trace.f_fb + trace.f_ff)
    force = mass_second_difference(dq, masses, ts) - zoh_average(df)
    finite = np.ones(len(log), dtype=bool)
    for name in LOG_CHANNELS[1:]:
        finite &= np.isfinite(getattr(log, name)).all(axis=1)
    valid = finite.copy()
    valid[1:] &= finite[:-1]
    valid[2:] &= finite[:-2]
    valid[:2] = False
    error = -dq
    return Gap(
        error=np.where(finite[:, None], error, np.nan),
        force=np.where(valid[:, None], force, np.nan),
        valid=valid,
        nan_segments=nan_segments(log),
    )
