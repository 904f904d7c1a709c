r"""6-DOF closed-loop simulation of the NAPAS stage in torch (float64, batched).

Signal flow per sample ``k`` and axis ``i`` (see :mod:`napas_gpt.sim.plant` for the plant)::

    q_meas = q + n + g(state)                    interferometer (noise n, sensor effects g)
    e      = r - q_meas                          measured tracking error
    u_fb   = C(z) e                              feedback (DF2T state space, D != 0)
    u_cmd  = u_fb + u_ff                         commanded wrench
    F      = u_cmd + f(state) + e_z (F_dist(w_true) - m g) + f_exo     applied wrench
    q, v   <- exact ZOH double integrator of F

Feedforward: ``u_ff = m a_ref + e_z m g`` (rigid body, the controller's design masses)
plus, on z, the learned ``-F_dist_hat`` or the oracle (:mod:`~napas_gpt.sim.feedforward`),
plus the exported compensation wrench of the reference signals, if any
(:func:`~napas_gpt.sim.feedforward.feedforward_compensation`).

How it is computed
------------------
Everything exogenous is computed in batch first: reference, feedforward (the GP over the
whole trajectory in one call, :mod:`~napas_gpt.sim.feedforward`), air-mount motion, noise.
What remains per axis is an LTI closed loop, filtered in blocks
(:mod:`~napas_gpt.sim.lifted`), with a fixed point for the state-dependent terms
(:mod:`~napas_gpt.sim.solver`; the per-step :mod:`~napas_gpt.sim.dense` loop when the
passes do not contract).

*Initial state.* ``"equilibrium"`` (default): the loop has settled at the first sample's
inputs, ``x_0 = (I - A)^{-1} B [s_0; d_0]`` (``q = s_0``, ``v = 0``, the integrator holds
``-d_0 = m g - F_dist - ...`` including the effects' force there), as on a real stage that
dwelt at the start before logging.
``"rest"``: plant at ``r_0`` with zero velocity and an empty controller (integrator 0).

:func:`napas_gpt.sim.replay.replay` re-simulates a log on a nominal plant with the same
engine.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import DTYPE
from napas_gpt.errors import NapasError, whole_number
from napas_gpt.sim.control import StageController, controller_meta
from napas_gpt.sim.feedforward import (
    FeedforwardSpec,
    feedforward_compensation,
    feedforward_label,
    feedforward_z,
    preload_predictors,
)
from napas_gpt.sim.lifted import lifted_loop
from napas_gpt.sim.plant import RigidBodyPlant, StaticDisturbance
from napas_gpt.sim.problem import LoopProblem, LoopSolution, gravity_wrench, rigid_body_feedforward
from napas_gpt.sim.reference import Reference, as_reference
from napas_gpt.sim.result import SimResult, loop_result
from napas_gpt.sim.solver import DEFAULT_OPTIONS, LoopOptions, solve
from napas_gpt.sim.trajectory import Trajectory
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin.plant import Twin

__all__ = ["simulate"]

N_AXES = len(AXIS_NAMES)
Z = AXIS_NAMES.index("z")


def _air_mount_motion(
    plant: RigidBodyPlant,
    t: np.ndarray,
    rng: np.random.Generator,
    offset: np.ndarray | None,
) -> np.ndarray:
    """True coil/metrology pose (T x 6) from the plant's drift model (zero pose without one)."""
    if plant.drift is None:
        return np.zeros((len(t), N_AXES)) if offset is None else np.tile(offset, (len(t), 1))
    return np.asarray(plant.drift.sample(t, rng, offset=offset), dtype=np.float64)


@dataclass
class _Exogenous:
    ref: Tensor  # (B, T, 6)
    acc: Tensor
    noise: Tensor  # position noise (B, T, 6)
    q_cm_true: Tensor
    q_cm_meas: Tensor
    force: Tensor  # exogenous force (B, T, 6)


def _exogenous(
    reference: Reference,
    plant: RigidBodyPlant,
    batch: int,
    seed: int,
    *,
    shared_noise: bool,
    pose_offset: Any,
    force_disturbance: Any,
    where: str,
) -> _Exogenous:
    n = len(reference)
    ref = torch.as_tensor(np.broadcast_to(reference.pos, (batch, n, N_AXES)).copy(), dtype=DTYPE)
    acc = torch.as_tensor(np.broadcast_to(reference.acc, (batch, n, N_AXES)).copy(), dtype=DTYPE)
    offsets = None
    if pose_offset is not None:
        offsets = np.asarray(pose_offset, dtype=np.float64)
        if offsets.shape == (N_AXES,):
            offsets = np.broadcast_to(offsets, (batch, N_AXES))
        if offsets.shape != (batch, N_AXES) or not np.all(np.isfinite(offsets)):
            raise NapasError(
                f"{where}: pose_offset must be finite (6,) or (B x 6) with B={batch}, "
                f"got {np.shape(pose_offset)}"
            )
    position_std = np.asarray(plant.position_noise)
    pose_std = np.asarray(plant.pose_noise)
    noise_rows, cm_true, cm_meas = [], [], []
    for b in range(batch):
        # Separate streams per experiment (and per purpose) so that e.g. a different
        # feedforward never changes the noise a run sees.
        stream = np.random.SeedSequence([seed, 0 if shared_noise else b])
        drift_rng, noise_rng, pose_rng = (np.random.default_rng(s) for s in stream.spawn(3))
        offset = None if offsets is None else offsets[b]
        q_true = _air_mount_motion(plant, reference.t, drift_rng, offset)
        cm_true.append(q_true)
        cm_meas.append(q_true + pose_std * pose_rng.standard_normal((n, N_AXES)))
        noise_rows.append(position_std * noise_rng.standard_normal((n, N_AXES)))
    force = torch.zeros(batch, n, N_AXES, dtype=DTYPE)
    if force_disturbance is not None:
        f = torch.as_tensor(force_disturbance, dtype=DTYPE)
        try:
            force = force + f.expand(batch, n, N_AXES)
        except RuntimeError:
            raise NapasError(
                f"{where}: force_disturbance must broadcast to (B, T, 6) = ({batch}, {n}, 6), "
                f"got {tuple(f.shape)}"
            ) from None
        if not bool(torch.isfinite(force).all()):
            raise NapasError(f"{where}: force_disturbance has non-finite values")
    return _Exogenous(
        ref=ref,
        acc=acc,
        noise=torch.as_tensor(np.stack(noise_rows), dtype=DTYPE),
        q_cm_true=torch.as_tensor(np.stack(cm_true), dtype=DTYPE),
        q_cm_meas=torch.as_tensor(np.stack(cm_meas), dtype=DTYPE),
        force=force,
    )


def _plant_of(plant: Twin | RigidBodyPlant, noise: bool, where: str) -> RigidBodyPlant:
    if isinstance(plant, Twin):
        return plant_from_twin(plant, noise=noise)
    if isinstance(plant, RigidBodyPlant):
        return plant
    raise NapasError(f"{where}: plant must be a Twin or RigidBodyPlant, got {type(plant).__name__}")


def _batch_specs(
    feedforward: Any, compensation: Any, ref: Reference, batch: int | None, where: str
) -> list[Any]:
    """One feedforward spec per experiment: the batch size B from the reference, the
    feedforward and compensation lists and ``batch``, which must agree (1 broadcasts)."""
    specs = list(feedforward) if isinstance(feedforward, (list, tuple)) else None
    sizes = {len(specs)} if specs is not None else set()
    if isinstance(compensation, (list, tuple)):
        sizes.add(len(compensation))
    if ref.pos.ndim == 3:
        sizes.add(ref.pos.shape[0])
    if batch is not None:
        if int(batch) < 1:
            raise NapasError(f"{where}: batch must be >= 1, got {batch}")
        sizes.add(int(batch))
    sizes.discard(1)
    if len(sizes) > 1:
        raise NapasError(
            f"{where}: batch sizes disagree (reference / feedforward / compensation / batch):"
            f" {sizes}"
        )
    n_batch = sizes.pop() if sizes else 1
    if specs is None:
        return [feedforward] * n_batch
    return specs * n_batch if len(specs) == 1 else specs


def _feedforward(
    specs: list[Any],
    compensation: Any,
    ref: Reference,
    exogenous: _Exogenous,
    controller: StageController,
    plant_model: RigidBodyPlant,
    gravity: Tensor,
    rigid_body: bool,
    where: str,
) -> tuple[Tensor, list[dict[str, Any]], list[Any]]:
    """The feedforward wrench ``u_ff`` (B x T x 6) [N, N m]: the rigid-body one with the
    design masses (``m a_ref + m g``, if ``rigid_body``), the static z disturbance of each
    spec and the compensation; with the feedforward and compensation records (``gravity``:
    the plant's gravity wrench)."""
    if rigid_body:
        u_ff = rigid_body_feedforward(exogenous.acc, controller.masses, plant_model, gravity)
    else:
        u_ff = torch.zeros_like(exogenous.acc)
    cache: dict[int, tuple[StaticDisturbance, Any]] = {}
    ff_info = []
    ff_z = []
    for b, spec in enumerate(specs):
        f_z, info = feedforward_z(
            spec,
            exogenous.ref[b, :, :2],
            exogenous.q_cm_true[b],
            exogenous.q_cm_meas[b],
            plant_model,
            cache,
            where,
        )
        ff_z.append(f_z)
        ff_info.append(info)
    u_ff = u_ff.index_add(-1, torch.tensor([Z]), torch.stack(ff_z).unsqueeze(-1))
    signals = np.broadcast_to(ref.signals(), (len(specs), len(ref), 4 * N_AXES))
    u_comp, comp_info = feedforward_compensation(compensation, specs, signals, where)
    if u_comp is not None:
        u_ff = u_ff + u_comp
        for i, c in zip(ff_info, comp_info):
            if c:
                i["compensation"] = c
    return u_ff, ff_info, comp_info


def _run_info(
    solution: LoopSolution,
    seed: int,
    options: LoopOptions,
    ff_info: list[dict[str, Any]],
    comp_info: list[Any],
) -> dict[str, Any]:
    """The solver's record with the run's settings and the largest out-of-domain fraction
    of the GP feedforward and of the compensation over the batch (where there are any)."""
    info = dict(solution.info)
    info.update(
        {"seed": seed, "initial_state": options.initial_state, "block_length": options.block_length}
    )
    ood = [i.get("out_of_domain_fraction") for i in ff_info if "out_of_domain_fraction" in i]
    if ood:
        info["gp_out_of_domain_fraction"] = max(ood)
    comp_ood = [c["out_of_domain_fraction"] for c in comp_info if c]
    if comp_ood:
        info["compensation_out_of_domain_fraction"] = max(comp_ood)
    return info


def _simulation_result(
    ref: Reference,
    controller: StageController,
    exogenous: _Exogenous,
    problem: LoopProblem,
    solution: LoopSolution,
    labels: list[str],
    info: dict[str, Any],
    ff_info: list[dict[str, Any]],
) -> SimResult:
    """The run as a :class:`SimResult`: the measured pose is the position plus the
    interferometer noise and the sensor effects (module docstring)."""
    return loop_result(
        problem,
        solution,
        t=ref.t.copy(),
        ref=exogenous.ref,
        sensor_noise=exogenous.noise,
        q_cm=exogenous.q_cm_meas,
        constant_velocity=ref.constant_velocity.copy(),
        labels=labels,
        sample_rate=controller.fs,
        info=info,
        meta={
            "controller": controller_meta(controller).to_dict(),
            "feedforward": ff_info,
            "twin_ground_truth": problem.plant.ground_truth,
        },
    )


def simulate(
    reference: Trajectory | Reference,
    controller: StageController,
    plant: Twin | RigidBodyPlant,
    *,
    feedforward: FeedforwardSpec | Sequence[FeedforwardSpec] = None,
    seed: int = 0,
    batch: int | None = None,
    noise: bool = True,
    shared_noise: bool = False,
    rigid_body: bool = True,
    pose_offset: Any = None,
    force_disturbance: Any = None,
    z_reference: float = 0.0,
    options: LoopOptions = DEFAULT_OPTIONS,
    compensation: Any = "auto",
) -> SimResult:
    """Simulate the 6-DOF closed loop (module docstring) for a batch of experiments.

    Args:
        reference: an x-y :class:`Trajectory` (z at ``z_reference`` [m], rotations 0) or a
            6-DOF :class:`Reference` ((T x 6) or (B x T x 6)).
        controller: :func:`~napas_gpt.sim.control.design_controller` result; refused
            (NapasError with its margins) if unstable with the plant's true masses.
        plant: the "real" stage, a :class:`Twin` or a :class:`RigidBodyPlant` (which
            brings its own noise levels; ``noise`` switches a Twin's on or off).
        feedforward: on top of the rigid-body one (``rigid_body``: ``m a_ref + m g`` with
            the design masses): None, ``"oracle"``, a predictor file / loaded predictor /
            callable ``w -> F_hat``; or a sequence, one per batch element.
        seed, shared_noise: seed of the per-experiment noise and air-mount streams; with
            ``shared_noise`` every element sees the same (to compare feedforwards).
        batch: number of experiments B (default: from the reference / feedforward list).
        pose_offset: (6,) or (B x 6) air-mount offsets instead of random ones [m, rad].
        force_disturbance: extra exogenous wrench broadcastable to (B, T, 6) [N, N m].
        compensation: the compensation feedforward added to ``u_ff``: ``"auto"`` (a
            predictor artifact's own, when exported with one), None, or a source / one per
            element (:func:`~napas_gpt.sim.feedforward.feedforward_compensation`).
        options: how the loop is solved (:class:`~napas_gpt.sim.solver.LoopOptions`).

    Returns:
        :class:`SimResult` (torch tensors; ``to_log(meta, index)`` gives a log).

    Raises:
        NapasError: bad reference (shape, sampling, stage range), unstable controller,
            feedforward 'oracle' without a static disturbance, unreadable predictor file
            or one for another input layout, a diverging loop.

    Performance: the torch ops are small, so one torch thread is usually fastest
    (``docs/benchmarks.md``). The first call for a controller builds the lifted filter,
    cached for later calls.
    """
    where = "simulate"
    plant_model = _plant_of(plant, noise, where)
    ref = as_reference(reference, z_reference, where)
    ref.validate(where)
    loop = lifted_loop(controller, plant_model.masses, options.block_length, where)
    if abs(ref.ts - 1.0 / controller.fs) > 1e-9 * ref.ts:
        raise NapasError(
            f"{where}: reference sampled at {1 / ref.ts:g} Hz but the controller runs at "
            f"{controller.fs:g} Hz"
        )
    seed = whole_number(seed, "seed", where)
    specs = preload_predictors(_batch_specs(feedforward, compensation, ref, batch, where))
    exogenous = _exogenous(
        ref,
        plant_model,
        len(specs),
        seed,
        shared_noise=shared_noise,
        pose_offset=pose_offset,
        force_disturbance=force_disturbance,
        where=where,
    )
    gravity = gravity_wrench(plant_model)
    u_ff, ff_info, comp_info = _feedforward(
        specs, compensation, ref, exogenous, controller, plant_model, gravity, rigid_body, where
    )
    problem = LoopProblem(
        loop=loop,
        plant=plant_model,
        setpoint=exogenous.ref - exogenous.noise,
        force=u_ff + exogenous.force - gravity,
        feedforward=u_ff,
        q_cm_true=exogenous.q_cm_true,
        t=torch.as_tensor(ref.t, dtype=DTYPE),
        initial_state=options.initial_state,
        reference0=exogenous.ref[:, 0],
    )
    solution = solve(problem, options, where)
    info = _run_info(solution, seed, options, ff_info, comp_info)
    labels = [feedforward_label(s) for s in specs]
    return _simulation_result(ref, controller, exogenous, problem, solution, labels, info, ff_info)
