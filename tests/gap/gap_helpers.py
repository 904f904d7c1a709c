"""Helpers of the gap-diagnosis tests (a module, not conftest: importable by name)."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np

from napas_gpt.constants import CONTROL_RATE_HZ, NAPAS_MASSES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.gap.equivalent_force import mass_second_difference, zoh_average
from napas_gpt.gap.fit import PartData
from napas_gpt.gap.signals import Signals, signals_from_log
from napas_gpt.gap.sim_model import SimModel, resimulate
from napas_gpt.gap.terms import exogenous_term
from napas_gpt.sim.control import rigid_body_feedforward
from napas_gpt.testing import validation_move

ROOT = Path(__file__).resolve().parents[2]
FS = CONTROL_RATE_HZ
MASSES = np.asarray(NAPAS_MASSES)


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
    """A short log from the closed-loop engine: one x-y move, optional true terms.

    ``terms`` are simulator plug-ins (e.g. :func:`exogenous_term`, a fitted candidate's
    ``effect``) of the "real" stage; ``noise`` [m] white measurement noise on every axis.
    """
    ts = 1.0 / controller.fs
    traj = validation_move(
        np.array([[0.02, 0.02], [0.05, 0.04]]), ts, lead_in=0.2, lead_out=max(seconds - 1.0, 0.1)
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
    all_terms = list(terms)
    if noise:
        rng = np.random.default_rng(seed)
        values = noise * rng.standard_normal((n, 6))
        all_terms.append(exogenous_term("noise", "measurement", values, controller.fs))
    model = SimModel(controller=controller, masses=np.asarray(NAPAS_MASSES))
    trace = resimulate(template, model, all_terms, sig)
    meta = {"sample_rate": controller.fs, **(meta or {})}
    return dataclasses.replace(template, q=trace.q, f_fb=trace.f_fb, meta=meta)


def equivalent_force_noise(n, sigma_w, sigma_n, seed):
    """The equivalent force of pure noise: white force ``sigma_w`` [N] through A and white
    sensor noise ``sigma_n`` [m] through m D2 (n x 6, the NaN head zeroed)."""
    rng = np.random.default_rng(seed)
    w = sigma_w * rng.standard_normal((n, 6))
    s = sigma_n * rng.standard_normal((n, 6))
    x = zoh_average(w) + mass_second_difference(s, MASSES, 1 / FS)
    x[:2] = 0.0
    return x


def make_signals(t, fs=FS, **fields):
    """:class:`Signals` at times ``t`` [s] sampled at ``fs`` [Hz], with NAPAS masses; every
    pose, derivative and command not given is zero (T x 6)."""
    z = np.zeros((len(t), 6))
    for name in ("ref", "ref_vel", "ref_acc", "ref_jerk", "q", "q_cm", "f_cmd"):
        fields.setdefault(name, z)
    return Signals(t=t, fs=fs, masses=MASSES.copy(), **fields)


def _still_signals(n):
    z = np.zeros((n, 6))
    log = ClosedLoopLog(
        t=np.arange(n) / FS, ref=z, q=z, q_cm=z, f_fb=z, f_ff=z, meta={"sample_rate": FS}
    )
    return signals_from_log(log, NAPAS_MASSES)


def noise_part(x, noise):
    """A part whose gap is ``x`` (n x 6) on a standing stage, whitened with ``noise``."""
    part = PartData("p", _still_signals(len(x)), x, [(2, len(x))])
    part.prepare(noise)
    return part
