r"""Solving the closed loop with state-dependent terms: fixed point over the lifted filter.

*Fixed point for the state-dependent terms.* ``F_dist(w_true)`` depends on the actual
x, y; the dynamic and sensor effects on the simulated state. The errors are um while the
disturbance varies over cm, so: filter with the exogenous inputs, evaluate the
state-dependent terms on the result, re-filter the axes whose inputs changed, repeat until
the largest position change is below ``tol`` (1e-12 m). ``F_dist`` is the expensive term:
it is held while the cheap effects converge and then re-evaluated at the converged x, y
until a pass with a fresh ``F_dist`` changes nothing. With the rigid-body-decoupled plant
x and y do not depend on z, so without effects ``F_dist`` is evaluated once, at the exact
actual x, y, and z is filtered twice. Each effect contracts like ``|effect gain| * |T|``
per pass (T the complementary sensitivity, peak ~1.9 at 9.5 Hz); if the passes do not
contract (e.g. a large gain error or delay), the simulation falls back to the dense
per-step loop (:func:`simulate` ``method="dense"``), with a warning. The initial states
are described in :mod:`napas_gpt.sim.loop`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.errors import LoopDiverged, NapasError
from napas_gpt.sim.dense import solve_dense
from napas_gpt.sim.lifted import DEFAULT_BLOCK_LENGTH
from napas_gpt.sim.problem import LoopProblem, LoopSolution, StaticCache, effect_terms, loop_state

__all__ = ["DEFAULT_OPTIONS", "LoopOptions", "solve", "solve_fixed_point"]

N_AXES = len(AXIS_NAMES)
Z = AXIS_NAMES.index("z")


def solve_fixed_point(problem: LoopProblem, tol: float, max_iter: int) -> LoopSolution | None:
    """Pass-wise solution (module docstring); None if the passes do not contract."""
    plant, loop = problem.plant, problem.loop
    static = StaticCache(plant.static_disturbance, problem.q_cm_true)
    all_axes = torch.arange(N_AXES)
    setpoint, force = problem.setpoint, problem.force

    def filt(s: Tensor, d: Tensor, axes: Tensor) -> Tensor:
        return loop.run(
            s[..., axes], d[..., axes], axes, problem.initial_state, problem.reference0[:, axes]
        )

    y = filt(setpoint, force, all_axes)
    q, v, f_fb = y[..., 0], y[..., 1], y[..., 2]
    s_used, d_used = setpoint, force
    deltas: list[float] = []
    zeros = torch.zeros_like(q)
    f_eff, g_err = zeros, zeros
    # F_dist (expensive, z only) is held while the effects converge (module docstring).
    has_effects = bool(plant.dynamic_effects or plant.sensor_effects)
    f_dist = zeros[..., 0] if has_effects else static(q)
    fresh = static.model is None or not has_effects
    trend: list[float] = []  # deltas since the last F_dist update, for the divergence check
    converged = False
    for _ in range(max_iter):
        if has_effects:
            f_eff, g_err = effect_terms(plant, loop_state(problem, q, v, f_fb))
        s_new = setpoint - g_err
        d_new = (force + f_eff).index_add(-1, torch.tensor([Z]), f_dist.unsqueeze(-1))
        # Only axes whose inputs changed are re-filtered (x, y usually never are).
        # One pass over the inputs per axis set (NaN counts as changed, as in torch.equal).
        differs = ((s_new != s_used) | (d_new != d_used)).flatten(0, 1).any(dim=0)
        changed = torch.nonzero(differs).flatten().tolist()
        delta = 0.0
        if changed:
            axes = torch.tensor(changed)
            y_sel = filt(s_new, d_new, axes)
            delta = float((y_sel[..., 0] - q[..., axes]).detach().abs().max())
            q = q.index_copy(-1, axes, y_sel[..., 0])
            v = v.index_copy(-1, axes, y_sel[..., 1])
            f_fb = f_fb.index_copy(-1, axes, y_sel[..., 2])
            s_used, d_used = s_new, d_new
            deltas.append(delta)
            trend.append(delta)
            if not math.isfinite(delta):
                return None
            # Three growing passes in a row: the passes do not contract.
            if len(trend) >= 4 and trend[-1] > trend[-2] > trend[-3] > trend[-4]:
                return None
        if delta < tol:
            if fresh:
                converged = True
                break
            f_dist, fresh = static(q), True
            trend = []
        elif static.model is not None:
            fresh = False
    if not converged:
        return None
    return LoopSolution(
        q=q,
        v=v,
        f_fb=f_fb,
        f_dist=f_dist,
        f_effects=f_eff,
        measurement_error=g_err,
        info={
            "method": "fixed_point",
            "passes": len(deltas) + 1,
            "last_change_m": deltas[-1] if deltas else 0.0,
            "static_evaluations": static.evaluations,
        },
    )


@dataclass(frozen=True)
class LoopOptions:
    """How the closed loop is solved (the ``sim`` config's solver keys), SI units.

    Attributes:
        initial_state: ``"equilibrium"`` (settled at the first sample's inputs) or
            ``"rest"`` (plant at the first reference, empty controller).
        method: ``"fixed_point"`` (lifted filter + fixed point) or ``"dense"`` (per step).
        tol: fixed-point stop, largest position change between passes [m].
        max_iter: fixed-point passes before falling back to ``"dense"``.
        block_length: samples per block of the lifted filter.
    """

    initial_state: str = "equilibrium"
    method: str = "fixed_point"
    tol: float = 1e-12
    max_iter: int = 50
    block_length: int = DEFAULT_BLOCK_LENGTH

    def __post_init__(self) -> None:
        where = "sim options"
        if self.initial_state not in ("equilibrium", "rest"):
            raise NapasError(
                f"{where}: initial_state must be 'equilibrium' or 'rest', "
                f"got {self.initial_state!r}"
            )
        if self.method not in ("fixed_point", "dense"):
            raise NapasError(
                f"{where}: method must be 'fixed_point' or 'dense', got {self.method!r}"
            )
        if not (math.isfinite(float(self.tol)) and float(self.tol) > 0):
            raise NapasError(f"{where}: tol must be > 0 m, got {self.tol}")
        if int(self.max_iter) < 1 or int(self.block_length) < 1:
            raise NapasError(
                f"{where}: max_iter and block_length must be >= 1, got "
                f"{self.max_iter}, {self.block_length}"
            )


#: The default solver settings (frozen, so shareable as a default argument).
DEFAULT_OPTIONS = LoopOptions()


def solve(problem: LoopProblem, options: LoopOptions, where: str) -> LoopSolution:
    """The solution by ``options.method``; the dense loop if the fixed point diverges."""
    max_iter = options.max_iter
    names = [e.name for e in problem.plant.dynamic_effects + problem.plant.sensor_effects]
    solution = None
    if options.method == "fixed_point":
        solution = solve_fixed_point(problem, options.tol, max_iter)
        if solution is None:
            warnings.warn(
                f"{where}: the fixed-point passes did not contract within {max_iter} passes "
                f"(effects {names}); falling back to the dense per-step simulation",
                RuntimeWarning,
                stacklevel=3,
            )
    if solution is None:
        solution = solve_dense(problem)
    error = (solution.q - problem.setpoint).detach().abs()
    per_axis = error.reshape(-1, error.shape[-1]).amax(dim=0)
    runaway = per_axis.amax()
    if not bool(torch.isfinite(runaway)) or float(runaway) > 1.0:
        bad = ~torch.isfinite(per_axis) | (per_axis > 1.0)
        axes = tuple(AXIS_NAMES[i] for i in torch.nonzero(bad).flatten().tolist())
        raise LoopDiverged(
            f"{where}: the closed loop diverges on {', '.join(axes)} (tracking error "
            f"{float(runaway):.3g} m) with effects {names}: the controller is unstable with "
            "this plant",
            axes,
        )
    return solution
