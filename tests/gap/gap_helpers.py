"""Helpers of the gap-diagnosis tests (a module, not conftest: importable by name)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from napas_gpt.constants import NAPAS_MASSES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.gap.candidates import ExogenousTerm, signals_from_log
from napas_gpt.gap.replay import SimModel, replay
from napas_gpt.sim.control import rigid_body_feedforward
from napas_gpt.sim.trajectory import xy_path

ROOT = Path(__file__).resolve().parents[2]


def load_bench():
    """scripts/bench_gap.py as a module (the benchmark's case maker)."""
    spec = importlib.util.spec_from_file_location("bench_gap", ROOT / "scripts" / "bench_gap.py")
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules["bench_gap"] = module  # dataclasses resolve annotations through it
    spec.loader.exec_module(module)
    return module


def synthetic_log(
    controller,
    *,
    seconds: float = 1.5,
    terms=(),
    noise: float = 0.0,
    seed: int = 0,
    meta: dict | None = None,
) -> ClosedLoopLog:
    """A short log from the gap package's own loop: one x-y move, optional true terms."""
    ts = 1.0 / controller.fs
    traj = xy_path(
        np.array([[0.02, 0.02], [0.05, 0.04]]),
        0.05,
        0.5,
        10.0,
        500.0,
        ts,
        lead_in=0.2,
        lead_out=max(seconds - 1.0, 0.1),
    )
    n = len(traj)
    ref = np.zeros((n, 6))
    ref[:, :2] = traj.pos
    acc = np.zeros((n, 6))
    acc[:, :2] = traj.acc
    f_ff = rigid_body_feedforward(acc)
    template = ClosedLoopLog(
        t=np.arange(n) * ts,
        ref=ref,
        q=ref,
        q_cm=np.zeros((n, 6)),
        f_fb=np.zeros((n, 6)),
        f_ff=f_ff,
        meta={"sample_rate": controller.fs},
        source="<synthetic>",
    )
    sig = signals_from_log(template, NAPAS_MASSES)
    all_terms = [t(sig) if callable(t) else t for t in terms]
    if noise:
        rng = np.random.default_rng(seed)
        all_terms.append(ExogenousTerm("noise", "measurement", noise * rng.standard_normal((n, 6))))
    model = SimModel(controller=controller, masses=np.asarray(NAPAS_MASSES))
    trace = replay(template, model, all_terms, sig)
    return ClosedLoopLog(
        t=template.t,
        ref=ref,
        q=trace.q,
        q_cm=template.q_cm,
        f_fb=trace.f_fb,
        f_ff=f_ff,
        meta={"sample_rate": controller.fs, **(meta or {})},
        source="<synthetic>",
    )
