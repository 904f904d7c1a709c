r"""Sim side of the gap: the nominal model, matched to a log, and its re-simulation.

The nominal model (:class:`SimModel`) is what the sim knows: the rigid body (per-axis mass
or inertia, :math:`P(s) = 1/(m s^2)` after decoupling, exact zero-order-hold discretisation
at the log's own sample rate), the feedback controller, the logged feedforward, and what
has been learned so far -- a static disturbance model :math:`\hat d(w)` (the GP) as a z
plant force. Per sample ``k``::

    q_k   = y_k + s_k                         measured pose (s: measurement terms)
    u_k   = C(z) (r_k - q_k)                  feedback wrench, controller state space
    F_k   = u_k + f_ff,k + d_hat(w_k) + sum(force terms) - m g e_z
    y_k+1 = y_k + Ts v_k + Ts^2 / (2m) F_k,   v_k+1 = v_k + Ts / m F_k

started at equilibrium on the first reference sample (controller integrator preloaded with
the force that holds the stage), with the log's reference, feedforward and coil/metrology
pose as exogenous inputs.

*The controller* is the log's, whichever it is (the equivalent-force gap does not need it;
the error-domain gap and the shrink re-simulate with it), found in this order
(:func:`build_sim_model`): coefficients in ``meta.controller`` (``sos``, ``tf`` or ``ss``,
:class:`~napas_gpt.data.controller_meta.ControllerMeta`) are used as given
(:class:`~napas_gpt.sim.lti_controller.LTIStageController`); design settings are the sim's
design, or rebuilt from the log where they differ; without ``meta.controller`` it is read
from the log's error -> f_fb (:mod:`napas_gpt.gap.controller_id`: the sim's design if it
reproduces the log, else a least-squares ARX fit, its fit reported).

:func:`resimulate` runs it through the project's one closed-loop engine
(:func:`napas_gpt.sim.replay.replay`) with the fitted candidates as its plug-ins
(:meth:`napas_gpt.gap.terms.FittedCandidate.effect`). The learned static model enters
along the *logged* in-plane position (where the real stage was): one evaluation, and a
gap in x, y does not leak into z through the static map's gradient.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from napas_gpt.arrays import FloatArray
from napas_gpt.constants import AXIS_NAMES, GRAVITY, NAPAS_MASSES
from napas_gpt.data.controller_meta import ControllerMeta
from napas_gpt.data.log import LOG_CHANNELS, ClosedLoopLog, nan_segments
from napas_gpt.errors import NapasError
from napas_gpt.export.torch_export import load_predictor
from napas_gpt.gap.config import SimSection, section
from napas_gpt.gap.controller_id import controller_fit, identify_controller
from napas_gpt.gap.signals import Signals, hold_nan, signals_from_log
from napas_gpt.gap.terms import LinearForce, LinearSensorError, exogenous_term
from napas_gpt.sim.control import StageController, controller_meta, design_controller
from napas_gpt.sim.lti_controller import LTIStageController
from napas_gpt.sim.plant import RigidBodyPlant
from napas_gpt.sim.replay import replay
from napas_gpt.sim.solver import LoopOptions

StaticModel = Callable[[FloatArray], FloatArray]
Term = LinearForce | LinearSensorError

__all__ = [
    "SimModel",
    "SimTrace",
    "StaticModel",
    "build_sim_model",
    "check_log",
    "resimulate",
    "run_engine",
    "static_model_from_predictor",
]

#: Fixed-point tolerance of the re-simulation [m]: 500x below the interferometer noise,
#: and fewer passes than the simulator's default 1e-12 m.
REPLAY_TOL = 1e-11
_RULES = ("integrator_ratio", "lead_ratio", "lowpass_ratio", "lowpass_damping")


@dataclass
class SimModel:
    """The sim's current model of the stage (see module docstring).

    Attributes:
        controller: the feedback controller (six decoupled axes).
        masses: plant mass / inertia per axis [kg, kg m^2].
        gravity: [m/s^2] (z up).
        static_model: learned static z disturbance ``w (T x 8) -> F_z (T,)`` [N], or None.
        static_name: where the static model came from (for the report).
        notes: how the model was matched to the log (controller source, fit, ...).
        controller_source: ``'sim'`` (the sim's design), ``'log settings'`` (rebuilt from
            the log's design settings), ``'meta.controller sos'`` / ``tf`` / ``ss`` (the
            log's coefficients) or ``'identified'`` (from the log's error -> f_fb).
        controller_fit: per axis, the held-out VAF [%] of the controller against the
            log's error -> f_fb (:func:`napas_gpt.gap.controller_id.tail_vaf`), where it
            was evaluated (coefficients, identification); empty otherwise.
        matched_to: the log the model was matched to (:func:`build_sim_model`), or None.
        sim: the ``gap.sim`` config it was built from (to match another log the same way).
    """

    controller: StageController
    masses: FloatArray
    gravity: float = GRAVITY
    static_model: StaticModel | None = None
    static_name: str = "none"
    notes: list[str] = field(default_factory=list)
    controller_source: str = "sim"
    controller_fit: dict[str, float] = field(default_factory=dict)
    matched_to: str | None = None
    sim: SimSection | None = field(default=None, repr=False)
    _checked: set[int] = field(default_factory=set, repr=False, compare=False)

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
    predictor = load_predictor(path)

    def model(w: FloatArray) -> FloatArray:
        return np.asarray(predictor.predict(np.asarray(w, dtype=np.float64)), dtype=np.float64)

    return model


def _check_rate(sim: SimSection, log: ClosedLoopLog) -> None:
    fs_log = log.sample_rate
    if sim.fs is not None and not math.isclose(float(sim.fs), fs_log, rel_tol=1e-9):
        raise NapasError(
            f"{log.source}: sample_rate {fs_log:g} Hz differs from the sim's {float(sim.fs):g} Hz "
            f"(gap.sim.fs); the replay runs the controller at the log's rate, so set "
            f"gap.sim.fs={fs_log:g} if the controller ran at that rate (decimated logs cannot "
            "be replayed), or gap.sim.fs=null to follow the log"
        )


def _rebuild_from_log(
    log_meta: ControllerMeta, masses: tuple[float, ...], fs: float, where: str
) -> StageController:
    """The controller of the log's ``meta.controller`` (equal-bandwidth designs only)."""
    bandwidth = log_meta.uniform_bandwidth_hz
    if bandwidth is None:
        raise NapasError(
            f"{where}: meta.controller has per-axis bandwidths {list(log_meta.bandwidth_hz)}; "
            "gap.sim.controller_mismatch=use_log rebuilds equal-bandwidth designs only"
        )
    rules = {k: getattr(log_meta, k) for k in _RULES if getattr(log_meta, k) is not None}
    try:
        return design_controller(bandwidth, fs, log_meta.masses or masses, **rules)
    except NapasError as err:
        raise NapasError(f"{where}: meta.controller cannot be rebuilt: {err}") from None


def _response_difference(a: StageController, b: StageController) -> tuple[float, str, float]:
    """Largest ``|C_a - C_b| / (|C_a| + |C_b|)`` over the axes and a log grid up to 0.45 fs,
    with its axis and frequency [Hz]."""
    grid = np.logspace(math.log10(a.fs * 1e-5), math.log10(0.45 * a.fs), 200)
    worst = (0.0, AXIS_NAMES[0], float(grid[0]))
    for name, ca, cb in zip(AXIS_NAMES, a.axes, b.axes):
        ha, hb = ca.frequency_response(grid), cb.frequency_response(grid)
        rel = np.abs(ha - hb) / np.maximum(np.abs(ha) + np.abs(hb), 1e-300)
        i = int(np.argmax(rel))
        if rel[i] > worst[0]:
            worst = (float(rel[i]), name, float(grid[i]))
    return worst


#: Two controllers whose responses differ by less than this share are the same one.
SAME_RESPONSE_RTOL = 1e-4


def _match_controller(
    sim: SimSection, log: ClosedLoopLog, masses: tuple[float, ...], notes: list[str]
) -> tuple[StageController, str, dict[str, float]]:
    """The log's controller (module docstring): ``(controller, source, fit)``."""
    where = log.source
    ctrl = sim.controller
    settings = {k: float(getattr(ctrl, k)) for k in _RULES if getattr(ctrl, k) is not None}
    if ctrl.bandwidth_hz is not None:
        settings["bandwidth_hz"] = float(ctrl.bandwidth_hz)
    controller = design_controller(fs=log.sample_rate, masses=masses, **settings)
    if sim.controller_mismatch not in ("error", "use_log"):
        raise NapasError(
            "gap.sim.controller_mismatch must be 'error' or 'use_log', "
            f"got {sim.controller_mismatch!r}"
        )
    strict = sim.controller_mismatch == "error"
    raw = log.meta.get("controller")
    if raw is None:
        found, fits = identify_controller(
            log,
            controller,
            masses,
            order=sim.identify_order,
            min_vaf=float(sim.identify_min_vaf),
            design_only=strict,
        )
        fit = {f.axis: f.vaf_pct for f in fits}
        if found is controller:
            notes.append(
                "log has no meta.controller: the sim's controller reproduces its error -> f_fb "
                f"(held-out fit >= {min(fit.values()):.4g} % on every axis)"
            )
            return controller, "sim", fit
        notes.append(
            "log has no meta.controller: controller identified from its error -> f_fb "
            f"(least-squares ARX, held-out fit per axis: {'; '.join(f.describe() for f in fits)})"
        )
        return found, "identified", fit
    log_meta = ControllerMeta.from_dict(raw, where)
    form = log_meta.coefficient_form
    if not math.isclose(log_meta.fs, log.sample_rate, rel_tol=1e-9):
        what = f"the coefficients ({form}) are" if form else "its design settings give a controller"
        raise NapasError(
            f"{where}: meta.controller.fs {log_meta.fs:g} Hz differs from the log's "
            f"sample_rate {log.sample_rate:g} Hz (a resampled log?); {what} discrete at the "
            "rate the controller ran, so the log must be at that rate"
        )
    if form is not None:
        given = LTIStageController.from_meta(log_meta, masses, where)
        fit = controller_fit(given, log)
        if strict:
            rel, axis, freq = _response_difference(given, controller)
            if rel > SAME_RESPONSE_RTOL:
                raise NapasError(
                    f"{where}: log was made with another controller (meta.controller.{form} "
                    f"differs from the sim's on axis {axis} by {100 * rel:.3g} % at "
                    f"{freq:.4g} Hz); set gap.sim.controller_mismatch=use_log"
                )
        notes.append(
            f"controller from the log's meta.controller ({form} coefficients, used as given; "
            f"held-out fit to its error -> f_fb >= {min(fit.values()):.4g} %)"
        )
        _warn_poor_fit(fit, float(sim.identify_min_vaf), notes)
        return given, f"meta.controller {form}", fit
    diffs = log_meta.differences(controller_meta(controller), names=("log", "sim"))
    if not diffs:
        _warn_poor_fit(controller_fit(controller, log), float(sim.identify_min_vaf), notes)
        return controller, "sim", {}
    if strict:
        raise NapasError(
            f"{where}: log was made with another controller ({'; '.join(diffs)}); "
            "set gap.sim.controller to the log's settings or gap.sim.controller_mismatch=use_log"
        )
    notes.append(f"controller rebuilt from the log's meta.controller ({'; '.join(diffs)})")
    rebuilt = _rebuild_from_log(log_meta, masses, log.sample_rate, where)
    _warn_poor_fit(controller_fit(rebuilt, log), float(sim.identify_min_vaf), notes)
    return rebuilt, "log settings", {}


def _warn_poor_fit(fit: dict[str, float], min_vaf: float, notes: list[str]) -> None:
    """A WARNING note when the controller the log's meta names does not reproduce the
    log's error -> f_fb: the equivalent-force gap does not need the controller, but every
    replay does, and an identified controller this poor would be refused."""
    worst_axis = min(fit, key=fit.get)
    if fit[worst_axis] < min_vaf:
        notes.append(
            f"WARNING: the log's meta.controller reproduces its error -> f_fb to only "
            f"{fit[worst_axis]:.4g} % on {worst_axis} (< {min_vaf:g} %, gap.sim.identify_min_vaf): "
            "the log was probably made with another controller than its meta says"
        )


def build_sim_model(
    cfg: SimSection | Any,
    log: ClosedLoopLog,
    static_model: StaticModel | None = None,
) -> SimModel:
    """The nominal model from the ``gap.sim`` config (:class:`~napas_gpt.gap.config.SimSection`
    or a mapping of its keys), checked against ``log``.

    * ``fs``: the sim's sample rate [Hz]; null (default) follows the log. A set rate the log
      does not have is an error (the controller and the ZOH plant are discrete at the
      control rate; a decimated log cannot be replayed).
    * The controller, in this order: (1) coefficients in the log's ``meta.controller``
      (``sos``, ``tf`` or ``ss`` at the log's rate): used exactly, checked stable with the
      nominal masses; (2) design settings in ``meta.controller`` that differ from the sim's
      ``controller`` (``bandwidth_hz`` + design rules): rebuilt from the log (settings the
      log does not carry are not compared); (3) no ``meta.controller``: the sim's design if
      it reproduces the log's error -> f_fb, else identified from it
      (:func:`~napas_gpt.gap.controller_id.identify_controller`, ``identify_order``,
      ``identify_min_vaf``); the fit is in ``notes`` and ``controller_fit``.
      ``controller_mismatch``: ``use_log`` (default) as above; ``error`` refuses a log whose
      controller is not the sim's (settings that differ, coefficients whose response
      differs by more than 1e-4, or a log without meta that the sim's design does not
      reproduce).
    * ``masses``, ``gravity``: the rigid body.
    * ``predictor``: path of an exported GP predictor used as the learned static plant
      term (``static_model`` given programmatically takes precedence).
    """
    sim = section(SimSection, cfg, "gap.sim")
    _check_rate(sim, log)
    masses = tuple(float(m) for m in (sim.masses or NAPAS_MASSES))
    if len(masses) != 6 or not all(m > 0 for m in masses):
        raise NapasError(f"gap.sim.masses must be 6 positive values, got {masses}")
    notes: list[str] = []
    controller, source, fit = _match_controller(sim, log, masses, notes)
    static_name = "none"
    if static_model is not None:
        static_name = getattr(static_model, "__name__", "given")
    elif sim.predictor:
        static_model = static_model_from_predictor(str(sim.predictor))
        static_name = str(sim.predictor)
    return SimModel(
        controller=controller,
        masses=np.asarray(masses, dtype=np.float64),
        gravity=float(sim.gravity),
        static_model=static_model,
        static_name=static_name,
        notes=notes,
        controller_source=source,
        controller_fit=fit,
        matched_to=log.source,
        sim=sim,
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


@dataclass
class SimTrace:
    """One re-simulation's signals (T x 6): measured pose ``q``, true pose ``y``, wrenches."""

    q: FloatArray
    y: FloatArray
    f_fb: FloatArray
    f_ff: FloatArray
    static: FloatArray
    terms: list[str]

    @property
    def f_cmd(self) -> FloatArray:
        return self.f_fb + self.f_ff


def _static_values(model: SimModel, signals: Signals) -> FloatArray:
    """The learned static model along the logged path as a (T x 6) z force [N]."""
    n = len(signals)
    static = np.zeros((n, 6))
    if model.static_model is None:
        return static
    values = np.asarray(model.static_model(signals.w), dtype=np.float64).reshape(-1)
    if values.shape[0] != n:
        raise NapasError(
            f"static model ({model.static_name}) returned {values.shape[0]} values for {n} samples"
        )
    if not np.all(np.isfinite(values)):
        raise NapasError(f"static model ({model.static_name}) returned non-finite values")
    static[:, 2] = values
    return static


def _check_same_controller(log: ClosedLoopLog, model: SimModel) -> None:
    """A log other than the one ``model`` was matched to (a held-out log) must carry the
    same controller: with ``controller_mismatch=use_log`` it would otherwise be replayed
    with another log's controller. Checked once per log, for logs with ``meta.controller``
    against a model whose controller is not an estimate (a log without it is not
    identified again here)."""
    if model.sim is None or model.matched_to is None or log.source == model.matched_to:
        return
    if model.controller_source == "identified":
        return  # an estimate: compared with an exact description it would differ a little
    if log.meta.get("controller") is None or not math.isclose(
        log.sample_rate, model.fs, rel_tol=1e-9
    ):
        return  # (a log at another rate is the replay's one-line error)
    key = id(log)
    if key in model._checked:
        return
    other, _, _ = _match_controller(model.sim, log, tuple(float(m) for m in model.masses), [])
    rel, axis, freq = _response_difference(other, model.controller)
    if rel > SAME_RESPONSE_RTOL:
        raise NapasError(
            f"{log.source}: was made with another controller than {model.matched_to} (axis "
            f"{axis}: the response differs by {100 * rel:.3g} % at {freq:.4g} Hz); logs "
            "diagnosed together must share one controller"
        )
    model._checked.add(key)


def run_engine(
    log: ClosedLoopLog,
    model: SimModel,
    terms: Sequence[Term] = (),
    signals: Signals | None = None,
) -> tuple[Any, FloatArray]:
    """The closed-loop engine's result (torch, differentiable in the terms' parameters)
    for ``log`` on ``model`` + ``terms``, and the static model's values (T x 6).

    Across a NaN segment the sim is fed the last valid input (it must keep running); those
    samples are excluded from every statistic downstream.
    """
    _check_same_controller(log, model)
    if signals is None:
        signals = signals_from_log(log, model.masses)
    static = _static_values(model, signals)
    effects = list(terms)
    if model.static_model is not None:
        effects.append(exogenous_term("static_model", "force", static, signals.fs))
    filled = ClosedLoopLog(
        t=log.t,
        ref=np.ascontiguousarray(signals.ref),
        q=log.q,
        q_cm=np.ascontiguousarray(signals.q_cm),
        f_fb=log.f_fb,
        f_ff=hold_nan(log.f_ff),
        meta=dict(log.meta),
        source=log.source,
    )
    plant = RigidBodyPlant.nominal(model.masses, model.gravity)
    result = replay(
        filled, model.controller, plant, extra_effects=effects, options=LoopOptions(tol=REPLAY_TOL)
    )
    return result, static


def resimulate(
    log: ClosedLoopLog,
    model: SimModel,
    terms: Sequence[Term] = (),
    signals: Signals | None = None,
) -> SimTrace:
    """Replay ``log``'s reference, feedforward and pose through ``model`` (+ ``terms``).

    ``terms`` are fitted candidates as plug-ins (:meth:`FittedCandidate.effect`): force
    terms add to the plant input, measurement terms to the measured pose.
    """
    with torch.no_grad():
        result, static = run_engine(log, model, terms, signals)

    def arr(x: torch.Tensor) -> FloatArray:
        return x[0].detach().cpu().numpy().copy()

    return SimTrace(
        q=arr(result.q_meas),
        y=arr(result.q),
        f_fb=arr(result.f_fb),
        f_ff=arr(result.f_ff),
        static=static,
        terms=[t.name for t in terms],
    )
