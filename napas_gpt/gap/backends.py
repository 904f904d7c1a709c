"""Replay backends: the project's 6-DOF torch simulator, or the built-in per-axis loop.

``linear`` is :func:`napas_gpt.gap.replay.replay` (numpy, per-sample). ``torch`` runs
:func:`napas_gpt.sim.replay.replay` (lifted state-space filtering, fixed point for the
state-dependent terms) with the fitted candidates wrapped as its dynamic / sensor effect
plug-ins. ``auto`` takes ``torch`` when the simulator is importable. Both replay the same
model (exact ZOH rigid body, the same controller state space, equilibrium start).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from typing import Any

import numpy as np

from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.errors import NapasError
from napas_gpt.gap.candidates import (
    ExogenousTerm,
    LoopTerm,
    Signals,
    _hold_nan,
    signals_from_log,
)
from napas_gpt.gap.replay import SimModel, SimTrace, replay

__all__ = ["available_backends", "replay_with", "resolve_backend"]


def available_backends() -> list[str]:
    out = ["linear"]
    if importlib.util.find_spec("napas_gpt.sim.loop") is not None:
        out.insert(0, "torch")
    return out


def resolve_backend(name: str) -> str:
    name = str(name)
    if name not in ("auto", "torch", "linear"):
        raise NapasError(f"gap.sim.backend must be 'auto', 'torch' or 'linear', got {name!r}")
    avail = available_backends()
    if name == "auto":
        return avail[0]
    if name not in avail:
        raise NapasError(f"gap.sim.backend={name}: the closed-loop simulator is not available")
    return name


def replay_with(
    backend: str,
    log: ClosedLoopLog,
    model: SimModel,
    terms: Sequence[LoopTerm] = (),
    signals: Signals | None = None,
) -> SimTrace:
    """Replay ``log`` through ``model`` (+ ``terms``) with the resolved ``backend``."""
    if signals is None:
        signals = signals_from_log(log, model.masses)
    if resolve_backend(backend) == "linear":
        return replay(log, model, terms, signals)
    return _replay_torch(log, model, terms, signals)


def _replay_torch(
    log: ClosedLoopLog, model: SimModel, terms: Sequence[LoopTerm], signals: Signals
) -> SimTrace:
    import torch

    from napas_gpt.effects import DynamicEffect, SensorEffect
    from napas_gpt.sim.plant import RigidBodyPlant
    from napas_gpt.sim.replay import replay as sim_replay

    ts = 1.0 / log.sample_rate

    def rows(state: Any) -> np.ndarray:
        # The simulator passes whole trajectories (fixed point) or windows (dense
        # fallback); the window's log sample numbers come from its time stamps.
        return np.rint(state.t.detach().cpu().numpy() / ts).astype(np.int64)

    def evaluate(term: LoopTerm, state: Any) -> Any:
        out = []
        index = rows(state)
        for b in range(state.position.shape[0]):
            y = state.position[b].detach().cpu().numpy()
            v = state.velocity[b].detach().cpu().numpy()
            f = state.command[b].detach().cpu().numpy()
            out.append(term.trajectory(y, v, np.nan_to_num(f), index))
        return torch.as_tensor(np.stack(out), dtype=torch.float64)

    class _Force(DynamicEffect):
        name = "gap_term"

        def __init__(self, term: LoopTerm) -> None:
            super().__init__()
            self.term = term
            self.name = term.name

        def history_samples(self, ts: float) -> int:
            return 64

        def force(self, state: Any) -> Any:
            return evaluate(self.term, state)

    class _Sensor(SensorEffect):
        name = "gap_term"

        def __init__(self, term: LoopTerm) -> None:
            super().__init__()
            self.term = term
            self.name = term.name

        def measurement_error(self, state: Any) -> Any:
            return evaluate(self.term, state)

    for t in terms:
        t.prepare(signals)
    terms = list(terms)
    static_values = np.zeros((len(log), 6))
    if model.static_model is not None:
        # The learned static model enters along the *logged* in-plane position (where the
        # real stage was), exactly as in the linear backend: one evaluation, and a gap in
        # x, y does not leak into z through the static map's gradient.
        static_values[:, 2] = np.asarray(model.static_model(signals.w), dtype=np.float64).reshape(
            -1
        )
        terms.append(ExogenousTerm("static_model", "force", static_values))
    effects = [(_Force(t) if t.enters == "force" else _Sensor(t)) for t in terms]
    plant = RigidBodyPlant.nominal(model.masses, model.gravity)
    filled = ClosedLoopLog(
        t=log.t,
        ref=np.ascontiguousarray(signals.ref),
        q=log.q,
        q_cm=np.ascontiguousarray(signals.q_cm),
        f_fb=log.f_fb,
        f_ff=_hold_nan(log.f_ff),
        meta=dict(log.meta),
        source=log.source,
    )
    with torch.no_grad():
        # 1e-11 m fixed-point tolerance: 500x below the interferometer noise, and fewer
        # passes than the simulator's default 1e-12 m.
        result = sim_replay(filled, model.controller, plant, extra_effects=effects, tol=1e-11)
    return SimTrace(
        q=result.q_meas[0].numpy().copy(),
        y=result.q[0].numpy().copy(),
        f_fb=result.f_fb[0].numpy().copy(),
        f_ff=result.f_ff[0].numpy().copy(),
        static=static_values,
        terms=[t.name for t in terms if t.name != "static_model"],
    )
