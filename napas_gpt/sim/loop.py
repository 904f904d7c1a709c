r"""6-DOF closed-loop simulation of the NAPAS stage in torch (float64, batched).

Signal flow per sample ``k`` and axis ``i`` (see :mod:`napas_gpt.sim.plant` for the plant)::

    q_meas = q + n + g(state)                    interferometer (noise n, sensor effects g)
    e      = r - q_meas                          measured tracking error
    u_fb   = C(z) e                              feedback (DF2T state space, D != 0)
    u_cmd  = u_fb + u_ff                         commanded wrench
    F      = u_cmd + f(state) + e_z (F_dist(w_true) - m g) + f_exo     applied wrench
    q, v   <- exact ZOH double integrator of F

Feedforward
-----------
``u_ff = m a_ref + e_z m g`` (rigid body, design masses of the controller) plus the learned
augmentation on z: ``-F_dist_hat(w_ff)`` from an exported predictor *file* with
``w_ff = [x_ref, y_ref, q_cm_meas]`` (paper Section 4: the reference replaces the measured
x, y; the pose is the eddy-current estimate), or the ``oracle`` ``-F_dist(w_oracle)`` with
the twin's true disturbance at the reference and the true pose (the best a static
feedforward can do).

How it is computed
------------------
Everything exogenous is computed in batch first: reference, feedforward (the GP over the
whole trajectory in one call), air-mount motion, noise. What remains per axis is an LTI
closed loop ``x[k+1] = A x[k] + B [s; d]``, ``[q; v; u_fb] = C x + D [s; d]`` with the two
inputs ``s = r - n - g`` (what the controller is told the position should be) and
``d = u_ff + f + e_z (F_dist - m g) + f_exo`` (every force except feedback), state
``x = [q, v, x_C]`` (plant, 4 controller states).

*Lifted (block) filtering.* The LTI loop is run ``L`` samples at a time
(:class:`LiftedLoop`): with ``Phi = A^L``, ``Gamma = [A^{L-1} B, ..., B]``,
``O = [C; C A; ...; C A^{L-1}]`` and the block-Toeplitz ``H`` of the Markov parameters
(``D`` on the diagonal, ``C A^{i-j-1} B`` below),

.. math::
    x_{j+1} = \Phi x_j + \Gamma u_j, \qquad y_j = O x_j + H u_j

for block ``j``. All ``H u_j`` and ``Gamma u_j`` are one batched matmul; the block-state
recursion is a log-depth (Hillis-Steele) prefix scan with the powers ``Phi^(2^i)``. It is
the state-space recursion of a per-sample loop reordered into matmuls; no
transfer-function polynomials (their coefficients lose ~1e-6 near 0.1 Hz, where the
closed-loop poles bunch near z = 1). Two coordinate changes keep it as accurate as the
per-sample recursion (see :class:`LiftedLoop`): the loop runs for the *deviation* from
exact tracking of ``s`` (the cm-scale reference never enters the filter, only its second
difference), in *real modal* coordinates (the physical ``A`` is strongly non-normal,
``max_k ||A^k|| ~ 2e5``, which ruins products of its powers). Measured against a
long-double recursion: 4e-15 m on a 2e-4 m error with a cm-scale reference.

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
per-step loop (:func:`simulate` ``method="dense"``), with a warning.

*Initial state.* ``"equilibrium"`` (default): the loop has settled at the first sample's
inputs, ``x_0 = (I - A)^{-1} B [s_0; d_0]`` (``q = s_0``, ``v = 0``, the integrator holds
``-d_0 = m g - F_dist - ...`` including the effects' force there), as on a real stage that
dwelt at the start before logging.
``"rest"``: plant at ``r_0`` with zero velocity and an empty controller (integrator 0).

Replay
------
:func:`replay` takes a :class:`~napas_gpt.data.log.ClosedLoopLog` (the machine's or the
twin's), its reference, pose estimate (as the true pose of the model) and logged
feedforward, and simulates a *nominal* plant (:meth:`RigidBodyPlant.nominal`: rigid body,
optionally the learned ``F_dist_hat`` as a plant term, candidate effects) without noise.
Both methods are torch end to end, so ``result.error`` is differentiable w.r.t. effect
parameters made trainable with :meth:`~napas_gpt.effects.LoopEffect.trainable`
(``"fixed_point"`` differentiates the unrolled passes; ``"dense"`` the per-step loop).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.effects import DTYPE, DynamicEffect, LoopState, SensorEffect
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import StageController, check_stable
from napas_gpt.sim.plant import RigidBodyPlant, StaticDisturbance
from napas_gpt.sim.trajectory import DEFAULT_STAGE_RANGE, Phase, Trajectory
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.twin.plant import AirMountDrift, Twin

__all__ = [
    "DEFAULT_BLOCK_LENGTH",
    "FeedforwardSpec",
    "LiftedLoop",
    "Reference",
    "SimResult",
    "closed_loop_matrices",
    "load_feedforward_predictor",
    "predictor_function",
    "real_modal_form",
    "replay",
    "simulate",
]

N_AXES = len(AXIS_NAMES)
Z = AXIS_NAMES.index("z")

#: Samples per block of the lifted filter: the Toeplitz matmul grows with L, the scan
#: depth with log(T / L); 32 is near the optimum for 2-80k samples on a 2-core CPU.
DEFAULT_BLOCK_LENGTH = 32

# Rows per call of a static disturbance model. The twin's random Fourier-feature field
# makes (rows x 256) temporaries; ~1 MB ones stay in the allocator's cache, larger ones are
# fresh page-faulted memory every call (3-4x slower on a 2-core machine).
_STATIC_CHUNK = 1024

#: What may be passed as feedforward augmentation for one experiment: None (rigid body
#: only), "oracle", a predictor file path, a loaded predictor or a callable w -> F_hat.
FeedforwardSpec = Any


# ------------------------------------------------------------------------------ reference
@dataclass(frozen=True)
class Reference:
    """A sampled 6-DOF reference, ``pos``/``vel``/``acc`` (T x 6) or (B x T x 6), SI units.

    Attributes:
        t: (T,) sample times [s], uniform at ``ts``.
        pos, vel, acc: reference pose and its derivatives, axis order x, y, z, rx, ry, rz.
        ts: sampling time [s].
        constant_velocity: (T,) bool, constant-velocity phase of the x-y moves.
        phase: (T,) int8 :class:`~napas_gpt.sim.trajectory.Phase` code.
    """

    t: NDArray[np.float64]
    pos: NDArray[np.float64]
    vel: NDArray[np.float64]
    acc: NDArray[np.float64]
    ts: float
    constant_velocity: NDArray[np.bool_]
    phase: NDArray[np.int8]

    @classmethod
    def from_trajectory(
        cls,
        trajectory: Trajectory,
        z: float = 0.0,
        rotations: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> Reference:
        """x, y from an :func:`~napas_gpt.sim.trajectory.xy_path`; z and rotations constant."""
        n = len(trajectory)
        pos = np.zeros((n, N_AXES))
        vel = np.zeros((n, N_AXES))
        acc = np.zeros((n, N_AXES))
        pos[:, :2], vel[:, :2], acc[:, :2] = trajectory.pos, trajectory.vel, trajectory.acc
        pos[:, 2] = float(z)
        pos[:, 3:] = np.asarray(rotations, dtype=np.float64)
        return cls(
            t=trajectory.t.copy(),
            pos=pos,
            vel=vel,
            acc=acc,
            ts=float(trajectory.ts),
            constant_velocity=trajectory.constant_velocity.copy(),
            phase=trajectory.phase.copy(),
        )

    @classmethod
    def constant(cls, position: Any, duration: float, ts: float) -> Reference:
        """Standstill at ``position`` (6,) or (B x 6) for ``duration`` seconds."""
        position = np.asarray(position, dtype=np.float64)
        n = int(round(float(duration) / float(ts))) + 1
        if position.ndim == 1:
            pos = np.broadcast_to(position, (n, position.shape[0])).copy()
        else:
            pos = np.broadcast_to(position[:, None, :], (position.shape[0], n, position.shape[1]))
            pos = pos.copy()
        return cls(
            t=np.arange(n) * float(ts),
            pos=pos,
            vel=np.zeros_like(pos),
            acc=np.zeros_like(pos),
            ts=float(ts),
            constant_velocity=np.zeros(n, dtype=bool),
            phase=np.full(n, int(Phase.STANDSTILL), dtype=np.int8),
        )

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def validate(
        self,
        where: str,
        stage_range: tuple[tuple[float, float], tuple[float, float]] = DEFAULT_STAGE_RANGE,
    ) -> None:
        """Shapes, finiteness, uniform sampling and the x-y stage range."""
        n = len(self)
        if n < 2:
            raise NapasError(f"{where}: reference needs >= 2 samples, got {n}")
        if not (math.isfinite(self.ts) and self.ts > 0.0):
            raise NapasError(f"{where}: reference ts must be > 0 s, got {self.ts}")
        for name in ("pos", "vel", "acc"):
            a = getattr(self, name)
            if a.ndim not in (2, 3) or a.shape[-2:] != (n, N_AXES):
                raise NapasError(
                    f"{where}: reference {name} must be (T x 6) or (B x T x 6) with T={n}, "
                    f"got {a.shape}"
                )
            if not np.all(np.isfinite(a)):
                raise NapasError(f"{where}: reference {name} has non-finite values")
        if np.any(np.abs(np.diff(self.t) - self.ts) > 1e-9 * max(self.ts, 1.0)):
            raise NapasError(f"{where}: reference t is not uniformly sampled at ts={self.ts:g} s")
        (xmin, xmax), (ymin, ymax) = stage_range
        x, y = self.pos[..., 0], self.pos[..., 1]
        if x.min() < xmin or x.max() > xmax or y.min() < ymin or y.max() > ymax:
            raise NapasError(
                f"{where}: reference leaves the stage range x in [{xmin:g}, {xmax:g}], "
                f"y in [{ymin:g}, {ymax:g}] m (x in [{x.min():g}, {x.max():g}], "
                f"y in [{y.min():g}, {y.max():g}] m)"
            )


def _as_reference(reference: Trajectory | Reference, z: float, where: str) -> Reference:
    if isinstance(reference, Trajectory):
        return Reference.from_trajectory(reference, z=z)
    if isinstance(reference, Reference):
        return reference
    raise NapasError(
        f"{where}: reference must be a Trajectory or Reference, got {type(reference).__name__}"
    )


# ------------------------------------------------------------------------- LTI closed loop
def closed_loop_matrices(
    controller: StageController, masses: Sequence[float]
) -> tuple[NDArray[np.float64], ...]:
    """Per-axis closed loop ``(A, B, C, D)``, shapes (6, 6, 6), (6, 6, 2), (6, 3, 6), (6, 3, 2).

    State ``[q, v, x_C]`` (plant position, velocity, DF2T controller state), inputs
    ``[s, d]`` (setpoint minus measurement noise, non-feedback force), outputs
    ``[q, v, u_fb]``; with ``b_q = Ts^2 / (2 m)``, ``b_v = Ts / m`` and the controller
    ``(A_C, B_C, C_C, D_C)`` (:meth:`~napas_gpt.sim.control.AxisController.state_space`)::

        A = [[1 - b_q D_C, Ts, b_q C_C],     B = [[b_q D_C, b_q],    C = [[1, 0, 0],
             [  - b_v D_C,  1, b_v C_C],          [b_v D_C, b_v],         [0, 1, 0],
             [  - B_C,      0, A_C    ]]          [B_C,     0  ]]         [-D_C, 0, C_C]]
        D = [[0, 0], [0, 0], [D_C, 0]]
    """
    if len(masses) != N_AXES or len(controller.axes) != N_AXES:
        raise NapasError(f"closed_loop_matrices: need {N_AXES} axes and masses")
    ts = 1.0 / controller.fs
    mats = []
    for axis, mass in zip(controller.axes, masses):
        a_c, b_c, c_c, d_c = axis.state_space()
        n_c = a_c.shape[0]
        bq, bv = ts**2 / (2.0 * mass), ts / mass
        dc = float(d_c[0, 0])
        n = 2 + n_c
        a = np.zeros((n, n))
        a[0, 0], a[0, 1], a[0, 2:] = 1.0 - bq * dc, ts, bq * c_c[0]
        a[1, 0], a[1, 1], a[1, 2:] = -bv * dc, 1.0, bv * c_c[0]
        a[2:, 0], a[2:, 2:] = -b_c[:, 0], a_c
        b = np.zeros((n, 2))
        b[0], b[1], b[2:, 0] = (bq * dc, bq), (bv * dc, bv), b_c[:, 0]
        c = np.zeros((3, n))
        c[0, 0], c[1, 1], c[2, 0], c[2, 2:] = 1.0, 1.0, -dc, c_c[0]
        d = np.zeros((3, 2))
        d[2, 0] = dc
        mats.append((a, b, c, d))
    return tuple(np.stack([m[i] for m in mats]) for i in range(4))


def real_modal_form(
    a: NDArray[np.float64], b: NDArray[np.float64], c: NDArray[np.float64]
) -> tuple[
    NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float
]:
    """Similarity transform ``x = V z`` to real block-diagonal (modal) form.

    Returns ``(Lambda, V^-1 B, C V, V, cond(V))``: a real eigenvalue gives a 1x1 block, a
    pair ``sigma +- j omega`` with eigenvector ``v_r + j v_i`` the 2x2 block
    ``[[sigma, omega], [-omega, sigma]]`` on the columns ``[v_r, v_i]``. The matrix is
    balanced first (power-of-2 diagonal scaling, exact). Why: the closed loop is strongly
    non-normal (``max_k ||A^k|| ~ 2e5`` in the physical coordinates), so powers ``A^L``
    and their products amplify rounding; the blocks of ``Lambda`` are scaled rotations,
    whose powers are as accurate as the eigenvalues.
    """
    import scipy.linalg

    balanced, scaling = scipy.linalg.matrix_balance(a, permute=False)
    eigenvalues, vectors = np.linalg.eig(balanced)
    n = a.shape[0]
    columns, blocks = [], []
    used = np.zeros(n, dtype=bool)
    order = np.argsort(-np.abs(eigenvalues), kind="stable")
    for i in order:
        if used[i]:
            continue
        lam, vec = eigenvalues[i], vectors[:, i]
        if abs(lam.imag) <= 1e-13 * max(abs(lam), 1.0):
            used[i] = True
            columns.append([np.real(vec) / np.linalg.norm(np.real(vec))])
            blocks.append(np.array([[lam.real]]))
            continue
        # Pair with its conjugate (the closest unused eigenvalue to conj(lam)).
        candidates = [j for j in range(n) if not used[j] and j != i]
        j = min(candidates, key=lambda k: abs(eigenvalues[k] - np.conj(lam)))
        used[i] = used[j] = True
        if lam.imag < 0:
            lam, vec = np.conj(lam), np.conj(vec)
        scale = np.linalg.norm(vec)
        columns.append([np.real(vec) / scale, np.imag(vec) / scale])
        blocks.append(np.array([[lam.real, lam.imag], [-lam.imag, lam.real]]))
    modal_vectors = np.column_stack([col for group in columns for col in group])
    transform = scaling @ modal_vectors  # x = S V_bal z
    lam = scipy.linalg.block_diag(*blocks)
    inverse = np.linalg.inv(transform)
    return lam, inverse @ b, c @ transform, transform, float(np.linalg.cond(modal_vectors))


class LiftedLoop:
    r"""The six per-axis LTI closed loops, filtered ``L`` samples at a time (module docstring).

    Two coordinate changes keep it as accurate as a per-sample recursion in float64:

    *Tracking deviation.* The reference is cm-scale while the errors are um, so the loop
    is run for the deviation ``dx = x - x_r`` from the exact-tracking state
    ``x_r[k] = [s[k], w[k], 0]`` with ``w[k] = (s[k+1] - s[k]) / Ts``. Substituting into
    ``x[k+1] = A x[k] + B [s; d]`` the large controller terms ``B_C s`` cancel
    analytically and

    .. math::
        dx[k+1] = A\,dx[k] + B' [d[k];\ \Delta^2 s[k] / T_s], \qquad
        B' = \begin{bmatrix} b_q & 0 \\ b_v & -1 \\ 0 & 0 \end{bmatrix},

    with ``Delta^2 s[k] = s[k+2] - 2 s[k+1] + s[k]`` (s is known in advance; it is held
    after the last sample). Outputs: ``q = s + dq``, ``v = w + dv``,
    ``u_fb = C_C dx_C - D_C dq``. This is exact algebra for any ``w``; the choice only
    makes the inputs small.

    *Real modal form.* The filter runs in ``dx = V z`` (:func:`real_modal_form`), where
    block powers are scaled rotations instead of the strongly non-normal ``A^L``.

    Args:
        controller: the stage controller.
        masses: the *true* plant masses / inertias.
        block_length: ``L``.
    """

    def __init__(
        self,
        controller: StageController,
        masses: Sequence[float],
        block_length: int = DEFAULT_BLOCK_LENGTH,
    ) -> None:
        if int(block_length) < 1:
            raise NapasError(f"LiftedLoop: block_length must be >= 1, got {block_length}")
        self.block_length = L = int(block_length)
        self.ts = ts = 1.0 / controller.fs
        a, b, c, d = closed_loop_matrices(controller, masses)
        n_axes, n, _ = a.shape
        masses_array = np.asarray(masses, dtype=np.float64)
        b_dev = np.zeros((n_axes, n, 2))
        b_dev[:, 0, 0] = ts**2 / (2.0 * masses_array)
        b_dev[:, 1, 0] = ts / masses_array
        b_dev[:, 1, 1] = -1.0
        # Controller matrices of each axis (the closed loop's A[2:, 0] is -B_C).
        self.controller_a = torch.as_tensor(a[:, 2:, 2:], dtype=DTYPE)
        self.controller_b = torch.as_tensor(-a[:, 2:, 0], dtype=DTYPE)
        self.controller_c = torch.as_tensor(c[:, 2, 2:], dtype=DTYPE)
        self.controller_d = torch.as_tensor(d[:, 2, 0], dtype=DTYPE)
        modal = [real_modal_form(a[i], b_dev[i], c[i]) for i in range(n_axes)]
        worst = max(m[4] for m in modal)
        if worst > 1e9:
            raise NapasError(
                f"LiftedLoop: the closed loop's eigenvectors are nearly dependent "
                f"(cond {worst:.3g}, repeated poles?); use method='dense'"
            )
        lam = np.stack([m[0] for m in modal])
        b_m = np.stack([m[1] for m in modal])
        c_m = np.stack([m[2] for m in modal])
        self.transform = torch.as_tensor(np.stack([m[3] for m in modal]), dtype=DTYPE)
        self.inverse_transform = torch.linalg.inv(self.transform)
        self.modal_condition = worst
        m_in, p = 2, c.shape[1]
        self.n_states, self.n_inputs, self.n_outputs = n, m_in, p
        self.lam, self.b, self.c = (torch.as_tensor(x, dtype=DTYPE) for x in (lam, b_m, c_m))
        powers = [np.broadcast_to(np.eye(n), (n_axes, n, n))]
        for _ in range(L):
            powers.append(lam @ powers[-1])
        markov = [c_m @ powers[i] @ b_m for i in range(L)]  # C Lambda^i B'
        self.phi = torch.as_tensor(powers[L], dtype=DTYPE)
        self.gamma = torch.as_tensor(
            np.concatenate([powers[L - 1 - j] @ b_m for j in range(L)], axis=2), dtype=DTYPE
        )
        self.observability = torch.as_tensor(
            np.concatenate([c_m @ powers[i] for i in range(L)], axis=1), dtype=DTYPE
        )
        # No direct feedthrough in deviation coordinates: u_fb = C_C dx_C - D_C dq.
        toeplitz = np.zeros((n_axes, L * p, L * m_in))
        for i in range(L):
            for j in range(i):
                toeplitz[:, i * p : (i + 1) * p, j * m_in : (j + 1) * m_in] = markov[i - j - 1]
        self.toeplitz = torch.as_tensor(toeplitz, dtype=DTYPE)
        self._phi_powers: list[Tensor] = [self.phi]
        self._eye = torch.eye(n, dtype=DTYPE)

    def _power_list(self, count: int) -> list[Tensor]:
        while len(self._phi_powers) < count:
            last = self._phi_powers[-1]
            self._phi_powers.append(last @ last)
        return self._phi_powers[:count]

    def equilibrium(self, setpoint: Tensor, force: Tensor, axes: Tensor) -> Tensor:
        """Physical steady state ``[s, 0, x_C]`` (B, n_sel, n) for constant ``s``, ``d`` (B, n_sel).

        At rest with ``e = 0`` the controller holds ``u_fb = -d``; ``x_C`` comes from the
        deviation system's ``(I - A)^-1 B' [d; 0]``, so the cm-scale ``s`` never enters
        the linear solve.
        """
        inputs = torch.stack([force, torch.zeros_like(force)], dim=-1)
        rhs = torch.einsum("anm,bam->ban", self.b[axes], inputs)
        lhs = (self._eye - self.lam[axes]).unsqueeze(0).expand(force.shape[0], -1, -1, -1)
        modal = torch.linalg.solve(lhs, rhs.unsqueeze(-1)).squeeze(-1)
        deviation = torch.einsum("anm,bam->ban", self.transform[axes], modal)
        return torch.cat(
            [setpoint.unsqueeze(-1), torch.zeros_like(setpoint).unsqueeze(-1), deviation[..., 2:]],
            dim=-1,
        )

    def feedback(self, controller_state: Tensor, error: Tensor, axes: Tensor) -> Tensor:
        """``u_fb = C_C x_C + D_C e`` (B, n_sel) for states (B, n_sel, n_C), errors (B, n_sel)."""
        return (
            torch.einsum("an,ban->ba", self.controller_c[axes], controller_state)
            + self.controller_d[axes] * error
        )

    def run(
        self,
        setpoint: Tensor,
        force: Tensor,
        axes: Tensor,
        initial_state: str,
        reference0: Tensor,
    ) -> Tensor:
        """Outputs ``[q, v, u_fb]`` (B, T, n_sel, 3) for ``s``, ``d`` (B, T, n_sel).

        ``axes`` (n_sel,) long: which axes' loops to run; ``initial_state``
        ``"equilibrium"`` or ``"rest"`` (plant at ``reference0`` (B, n_sel), controller 0).
        """
        batch, n_samples, n_sel = setpoint.shape
        L, n, p, ts = self.block_length, self.n_states, self.n_outputs, self.ts
        held = torch.cat([setpoint, setpoint[:, -1:], setpoint[:, -1:]], dim=1)
        step = held[:, 1:] - held[:, :-1]  # s[k+1] - s[k], T + 1 values
        curvature = (step[:, 1:] - step[:, :-1]) / ts  # Delta^2 s / Ts
        w = step[:, :-1] / ts
        if initial_state == "rest":
            deviation0 = torch.stack(
                [reference0 - setpoint[:, 0], -w[:, 0]] + [torch.zeros_like(w[:, 0])] * (n - 2),
                dim=-1,
            )
        else:
            deviation0 = self.equilibrium(setpoint[:, 0], force[:, 0], axes)
            deviation0 = deviation0.index_copy(
                -1, torch.tensor([0, 1]), torch.stack([torch.zeros_like(w[:, 0]), -w[:, 0]], -1)
            )
        state0 = torch.einsum("anm,bam->ban", self.inverse_transform[axes], deviation0)
        inputs = torch.stack([force, curvature], dim=-1)
        m = self.n_inputs
        n_blocks = -(-n_samples // L)
        pad = n_blocks * L - n_samples
        if pad:
            # Causal filter: samples past the end never influence the kept outputs.
            inputs = torch.cat([inputs, inputs.new_zeros(batch, pad, n_sel, m)], dim=1)
        # (B, nb, L, A, m) -> (A, L*m, B*nb): time-major inside a block.
        u = inputs.reshape(batch, n_blocks, L, n_sel, m).permute(3, 2, 4, 0, 1)
        u = u.reshape(n_sel, L * m, batch * n_blocks)
        forced = torch.bmm(self.gamma[axes], u).reshape(n_sel, n, batch, n_blocks)
        # Block-start states: S_0 = z0, S_j = Phi S_{j-1} + Gamma u_{j-1}; prefix scan
        # S_j = sum_{i<=j} Phi^(j-i) V_i with V_0 = z0, V_i = Gamma u_{i-1}.
        v = torch.cat([state0.permute(1, 2, 0).unsqueeze(-1), forced[..., :-1]], dim=-1)
        stride = 1
        for power in self._power_list(max(1, math.ceil(math.log2(max(n_blocks, 2))))):
            if stride >= n_blocks:
                break
            shifted = torch.bmm(power[axes], v[..., :-stride].reshape(n_sel, n, -1))
            head = v[..., :stride]
            tail = v[..., stride:] + shifted.reshape(n_sel, n, batch, n_blocks - stride)
            v = torch.cat([head, tail], dim=-1)
            stride *= 2
        states = v.reshape(n_sel, n, batch * n_blocks)
        y = torch.bmm(self.observability[axes], states) + torch.bmm(self.toeplitz[axes], u)
        y = y.reshape(n_sel, L, p, batch, n_blocks).permute(3, 4, 1, 0, 2)
        y = y.reshape(batch, n_blocks * L, n_sel, p)[:, :n_samples]
        # Back from the deviation: q = s + dq, v = w + dv (u_fb needs no correction).
        return torch.stack([setpoint + y[..., 0], w + y[..., 1], y[..., 2]], dim=-1)


# ------------------------------------------------------------------------- predictors
def load_feedforward_predictor(path: str | os.PathLike[str]) -> Any:
    """Load an exported predictor file (``.pt``, ``.pt2``, spec ``.pt``, C ``.so``).

    Goes through :func:`napas_gpt.export.load_predictor`, which checks the archive and
    the ``meta.json`` input layout (a file for another input layout raises NapasError).
    """
    from napas_gpt.export import load_predictor
    from napas_gpt.export.spec import INPUT_NAMES

    path = Path(path).expanduser()
    if not path.is_file():
        raise NapasError(f"predictor file {path} does not exist")
    loaded = load_predictor(path)
    names = loaded.meta.get("input_names")
    if names is not None and list(names) != list(INPUT_NAMES):
        raise NapasError(
            f"predictor {path}: input layout {names} is not the GP input w = {list(INPUT_NAMES)}"
        )
    return loaded


def predictor_function(
    predictor: Any,
) -> tuple[StaticDisturbance, Callable[[Tensor], tuple[Tensor, Tensor]] | None]:
    """``(F_hat(w), checked(w) -> (F_hat, out_of_domain))`` torch functions of ``w`` (N, 8).

    ``predictor``: a file path, a :class:`~napas_gpt.export.LoadedPredictor`, or a
    callable ``w -> F_hat`` (torch). TorchScript and spec predictors stay torch graphs
    (differentiable in ``w``); C predictors go through numpy.
    """
    from napas_gpt.export import LoadedPredictor

    if isinstance(predictor, (str, os.PathLike)):
        predictor = load_feedforward_predictor(predictor)
    if isinstance(predictor, LoadedPredictor):
        module = predictor.module
        if predictor.kind in ("torchscript", "spec"):

            def mean(w: Tensor) -> Tensor:
                return module(w)

            def checked(w: Tensor) -> tuple[Tensor, Tensor]:
                return module.forward_checked(w)

            return mean, checked
        if predictor.kind == "torch_export":
            checked = "out_of_domain" in predictor.meta.get("outputs", [])

            def mean_export(w: Tensor) -> Tensor:
                out = module(w)
                return out[0] if isinstance(out, (tuple, list)) else out

            def checked_export(w: Tensor) -> tuple[Tensor, Tensor]:
                y, flags = module(w)
                return y, flags

            return mean_export, (checked_export if checked else None)

        def mean_numpy(w: Tensor) -> Tensor:
            return torch.from_numpy(predictor.predict(w.detach().cpu().numpy()))

        def checked_numpy(w: Tensor) -> tuple[Tensor, Tensor]:
            y, flags = predictor.predict_checked(w.detach().cpu().numpy())
            return torch.from_numpy(y), torch.from_numpy(flags)

        return mean_numpy, checked_numpy
    if callable(predictor):
        return predictor, None
    raise NapasError(
        f"feedforward predictor must be a file path, a loaded predictor or a callable, "
        f"got {type(predictor).__name__}"
    )


def _evaluate_static(model: StaticDisturbance, w: Tensor) -> Tensor:
    """``model(w)`` for w (..., 8) in row chunks; keeps autograd only when w needs it."""
    flat = w.reshape(-1, w.shape[-1])
    track = torch.is_grad_enabled() and flat.requires_grad
    with torch.set_grad_enabled(track):
        parts = [model(flat[i : i + _STATIC_CHUNK]) for i in range(0, flat.shape[0], _STATIC_CHUNK)]
    out = torch.cat([torch.as_tensor(p, dtype=DTYPE).reshape(-1) for p in parts])
    return out.reshape(w.shape[:-1])


# ------------------------------------------------------------------------- result
@dataclass
class SimResult:
    """One batch of closed-loop runs; signals are torch float64 (B, T, 6) unless noted.

    Attributes:
        t: (T,) numpy sample times [s].
        ref: reference pose r [m, rad].
        q: true translator pose.
        q_meas: measured pose ``q + n + g``.
        q_cm: estimated coil/metrology pose (what the machine logs) [m, rad].
        q_cm_true: true coil/metrology pose.
        f_fb: feedback wrench u_fb [N, N m].
        f_ff: feedforward wrench u_ff (gravity compensation included).
        f_dist: (B, T) true static z disturbance at the actual position [N].
        f_effects: summed dynamic-effect wrench.
        measurement_error: summed sensor-effect error g.
        constant_velocity: (T,) numpy bool mask of the constant-velocity phases.
        labels: one name per batch element (e.g. the feedforward).
        sample_rate: [Hz].
        info: method, passes, convergence, out-of-domain fraction of the GP inputs, ...
        meta: controller / feedforward / plant description for :meth:`to_log`.
    """

    t: NDArray[np.float64]
    ref: Tensor
    q: Tensor
    q_meas: Tensor
    q_cm: Tensor
    q_cm_true: Tensor
    f_fb: Tensor
    f_ff: Tensor
    f_dist: Tensor
    f_effects: Tensor
    measurement_error: Tensor
    constant_velocity: NDArray[np.bool_]
    labels: list[str]
    sample_rate: float
    info: dict[str, Any] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def error(self) -> Tensor:
        """Measured tracking error ``ref - q_meas`` (what the machine sees and logs)."""
        return self.ref - self.q_meas

    @property
    def true_error(self) -> Tensor:
        """True tracking error ``ref - q``."""
        return self.ref - self.q

    @property
    def batch(self) -> int:
        return int(self.q.shape[0])

    def to_log(self, meta: dict[str, Any] | None = None, index: int = 0) -> ClosedLoopLog:
        """Batch element ``index`` as a :class:`ClosedLoopLog` (``q`` = measured pose)."""
        if not 0 <= index < self.batch:
            raise NapasError(f"SimResult.to_log: index {index} outside the batch of {self.batch}")

        def arr(x: Tensor) -> NDArray[np.float64]:
            return x[index].detach().cpu().numpy().copy()

        full = {
            "sample_rate": self.sample_rate,
            "units": {
                "t": "s",
                "ref": "m, m, m, rad, rad, rad",
                "q": "m, m, m, rad, rad, rad",
                "q_cm": "m, m, m, rad, rad, rad",
                "f_fb": "N, N, N, N m, N m, N m",
                "f_ff": "N, N, N, N m, N m, N m",
            },
            "source": "napas_gpt closed-loop simulation",
            "label": self.labels[index],
            **{k: v for k, v in self.meta.items() if k != "feedforward"},
            "feedforward": self.meta.get("feedforward", [{}] * self.batch)[index],
            "constant_velocity": _intervals(self.constant_velocity),
            "simulation": {k: v for k, v in self.info.items() if _jsonable(v)},
        }
        full.update(meta or {})
        return ClosedLoopLog(
            t=self.t.copy(),
            ref=arr(self.ref),
            q=arr(self.q_meas),
            q_cm=arr(self.q_cm),
            f_fb=arr(self.f_fb),
            f_ff=arr(self.f_ff),
            meta=full,
            source=f"<simulation {self.labels[index]}>",
        )


def _jsonable(value: Any) -> bool:
    return isinstance(value, (int, float, str, bool, list, dict, type(None)))


def _intervals(mask: NDArray[np.bool_]) -> list[list[int]]:
    """Half-open sample ranges [start, stop) where ``mask`` is true."""
    edges = np.diff(np.r_[0, mask.astype(int), 0])
    return [[int(a), int(b)] for a, b in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0])]


# ------------------------------------------------------------------------- exogenous part
def _air_mount_motion(
    drift: AirMountDrift | None,
    t: NDArray[np.float64],
    rng: np.random.Generator,
    offset: NDArray[np.float64] | None,
) -> NDArray[np.float64]:
    """True coil/metrology pose (T x 6): the twin's drift model, vectorised when it is stock.

    :class:`AirMountDrift` is an Ornstein-Uhlenbeck process; on a uniform grid its exact
    discretisation ``x[k] = a x[k-1] + sigma sqrt(1 - a^2) xi[k]`` is a first-order filter
    of white noise, run here with ``scipy.signal.lfilter`` instead of a Python loop (same
    distribution as :meth:`AirMountDrift.sample`, not the same random stream).
    """
    import scipy.signal

    if drift is None:
        return np.zeros((len(t), N_AXES)) if offset is None else np.tile(offset, (len(t), 1))
    if type(drift) is not AirMountDrift:
        return np.asarray(drift.sample(t, rng, offset=offset), dtype=np.float64)
    between = np.asarray(drift.between_std, dtype=np.float64)
    within = np.asarray(drift.within_std, dtype=np.float64)
    if offset is None:
        offset = np.asarray(drift.nominal, dtype=np.float64) + between * rng.standard_normal(6)
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.0
    a = math.exp(-dt / drift.correlation_time)
    xi = rng.standard_normal((len(t), N_AXES)) * within * math.sqrt(max(1.0 - a * a, 0.0))
    xi[0] = within * rng.standard_normal(N_AXES)  # stationary start
    state = scipy.signal.lfilter([1.0], [1.0, -a], xi, axis=0)
    return offset + state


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
        stream = np.random.SeedSequence([int(seed), 0 if shared_noise else b])
        drift_rng, noise_rng, pose_rng = (np.random.default_rng(s) for s in stream.spawn(3))
        offset = None if offsets is None else offsets[b]
        q_true = _air_mount_motion(plant.drift, reference.t, drift_rng, offset)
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


def _gp_inputs(xy: Tensor, pose: Tensor) -> Tensor:
    """GP input ``w = [x, y, q_cm]`` (..., 8) from x-y (..., 2) and the pose (..., 6)."""
    return torch.cat([xy, pose], dim=-1)


def _feedforward_label(spec: FeedforwardSpec) -> str:
    if spec is None:
        return "none"
    if isinstance(spec, str) and spec == "oracle":
        return "oracle"
    return "gp"


def _feedforward_z(
    spec: FeedforwardSpec,
    index: int,
    exogenous: _Exogenous,
    plant: RigidBodyPlant,
    cache: dict[int, tuple[StaticDisturbance, Any]],
    where: str,
) -> tuple[Tensor, dict[str, Any]]:
    """Learned / oracle z feedforward (T,) for batch element ``index`` and its description."""
    n = exogenous.ref.shape[1]
    if spec is None:
        return torch.zeros(n, dtype=DTYPE), {"type": "rigid_body"}
    if isinstance(spec, str) and spec == "oracle":
        if plant.static_disturbance is None:
            raise NapasError(
                f"{where}: feedforward='oracle' needs a plant with a static disturbance"
            )
        w = _gp_inputs(exogenous.ref[index, :, :2], exogenous.q_cm_true[index])
        return -_evaluate_static(plant.static_disturbance, w), {
            "type": "rigid_body+oracle",
            "inputs": "reference x, y and true coil/metrology pose",
        }
    key = id(spec)
    if key not in cache:
        cache[key] = predictor_function(spec)
    mean, checked = cache[key]
    w = _gp_inputs(exogenous.ref[index, :, :2], exogenous.q_cm_meas[index])
    flags = None
    if checked is None:
        f_hat = _evaluate_static(mean, w)
    else:
        with torch.no_grad():
            parts = [checked(w[i : i + _STATIC_CHUNK]) for i in range(0, n, _STATIC_CHUNK)]
        f_hat = torch.cat([torch.as_tensor(p[0], dtype=DTYPE).reshape(-1) for p in parts])
        flags = torch.cat([torch.as_tensor(p[1]).reshape(-1) for p in parts])
    info: dict[str, Any] = {
        "type": "rigid_body+gp",
        "inputs": "reference x, y and estimated coil/metrology pose",
    }
    if isinstance(spec, (str, os.PathLike)):
        info["predictor"] = str(spec)
    elif hasattr(spec, "path"):
        info["predictor"] = str(spec.path)
    if flags is not None:
        info["out_of_domain_fraction"] = float(flags.double().mean())
    if not bool(torch.isfinite(f_hat).all()):
        raise NapasError(f"{where}: the feedforward predictor returned non-finite values")
    return -f_hat, info


# ------------------------------------------------------------------------- solvers
@dataclass
class _Problem:
    """Everything a solver needs; exogenous inputs already combined."""

    loop: LiftedLoop
    plant: RigidBodyPlant
    setpoint: Tensor  # s_exo = r - n (B, T, 6)
    force: Tensor  # d_exo = u_ff + f_exo - m g e_z (B, T, 6)
    feedforward: Tensor  # u_ff (B, T, 6)
    q_cm_true: Tensor
    t: Tensor
    initial_state: str
    reference0: Tensor  # (B, 6) reference at k = 0 (for "rest")


@dataclass
class _Solution:
    q: Tensor
    v: Tensor
    f_fb: Tensor
    f_dist: Tensor
    f_effects: Tensor
    measurement_error: Tensor
    info: dict[str, Any]


def _state(problem: _Problem, q: Tensor, v: Tensor, f_fb: Tensor) -> LoopState:
    acc = torch.cat([torch.zeros_like(v[:, :1]), torch.diff(v, dim=1)], dim=1) / problem.loop.ts
    return LoopState(
        t=problem.t,
        position=q,
        velocity=v,
        acceleration=acc,
        command=f_fb + problem.feedforward,
        ts=problem.loop.ts,
    )


class _StaticCache:
    """Re-evaluates ``F_dist`` only when the actual x, y changed (it is the expensive part).

    Batch elements with identical inputs (e.g. feedforward variants on one noise
    realisation, whose x, y do not depend on the z feedforward) are evaluated once.
    """

    def __init__(self, model: StaticDisturbance | None, q_cm_true: Tensor) -> None:
        self.model, self.q_cm_true = model, q_cm_true
        self._xy: Tensor | None = None
        self._value: Tensor | None = None
        self.evaluations = 0

    def __call__(self, q: Tensor) -> Tensor:
        if self.model is None:
            return q.new_zeros(q.shape[:-1])
        xy = q[..., :2]
        if self._xy is not None and torch.equal(xy, self._xy):
            return self._value  # type: ignore[return-value]
        w = _gp_inputs(xy, self.q_cm_true)
        first: list[int] = []  # per batch element: the first element with the same inputs
        for b in range(w.shape[0]):
            same = next((a for a in sorted(set(first)) if torch.equal(w[a], w[b])), b)
            first.append(same)
        unique = sorted(set(first))
        values = _evaluate_static(self.model, w[unique])
        self._value = values[[unique.index(a) for a in first]]
        self._xy = xy
        self.evaluations += 1
        return self._value


def _effects(plant: RigidBodyPlant, state: LoopState) -> tuple[Tensor, Tensor]:
    forces = torch.zeros_like(state.position)
    errors = torch.zeros_like(state.position)
    for effect in plant.dynamic_effects:
        forces = forces + effect(state)
    for effect in plant.sensor_effects:
        errors = errors + effect(state)
    return forces, errors


def _solve_fixed_point(problem: _Problem, tol: float, max_iter: int) -> _Solution | None:
    """Pass-wise solution (module docstring); None if the passes do not contract."""
    plant, loop = problem.plant, problem.loop
    static = _StaticCache(plant.static_disturbance, problem.q_cm_true)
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
    # F_dist is by far the most expensive term and feeds z only: it is held while the cheap
    # effects converge and re-evaluated (at the converged x, y) only then; the solution is
    # accepted when a pass with a fresh F_dist changes no input.
    has_effects = bool(plant.dynamic_effects or plant.sensor_effects)
    f_dist = zeros[..., 0] if has_effects else static(q)
    fresh = static.model is None or not has_effects
    trend: list[float] = []  # deltas since the last F_dist update, for the divergence check
    converged = False
    for _ in range(max_iter):
        state = _state(problem, q, v, f_fb)
        f_eff, g_err = _effects(plant, state)
        s_new = setpoint - g_err
        d_new = (force + f_eff).index_add(-1, torch.tensor([Z]), f_dist.unsqueeze(-1))
        # Only axes whose inputs changed are re-filtered (x, y usually never are).
        changed = [
            i
            for i in range(N_AXES)
            if not (
                torch.equal(s_new[..., i], s_used[..., i])
                and torch.equal(d_new[..., i], d_used[..., i])
            )
        ]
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
    return _Solution(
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


class _History:
    """The last ``length`` samples of the loop signals, for the effects' causal window."""

    def __init__(self, length: int) -> None:
        self.length = length
        self.position: list[Tensor] = []
        self.velocity: list[Tensor] = []
        self.acceleration: list[Tensor] = []
        self.command: list[Tensor] = []
        self.times: list[int] = []

    def push(self, k: int, q: Tensor, v: Tensor, acc: Tensor) -> None:
        for store, value in ((self.position, q), (self.velocity, v), (self.acceleration, acc)):
            store.append(value)
            del store[: -self.length]
        self.times.append(k)
        del self.times[: -self.length]

    def push_command(self, command: Tensor) -> None:
        self.command.append(command)
        del self.command[: -self.length]

    def state(self, t: Tensor, ts: float, with_command: bool) -> LoopState:
        # Pre-start samples repeat the first one (the stage rested before k = 0).
        pad = self.length - len(self.position)

        def window(store: list[Tensor]) -> Tensor:
            return torch.stack([store[0]] * pad + store, dim=1)

        if with_command:
            command = window(self.command)
        else:
            # The current command does not exist yet when the sensor is read: NaN makes a
            # sensor effect that (wrongly) uses it visible instead of silently acausal.
            nan = torch.full_like(self.position[-1], float("nan"))
            past = self.command[-(len(self.position) - 1) :] if len(self.position) > 1 else []
            first = self.command[0] if self.command else nan
            command = torch.stack([first] * pad + past + [nan], dim=1)
        times = torch.tensor([self.times[0]] * pad + self.times)
        return LoopState(
            t=t[times],
            position=window(self.position),
            velocity=window(self.velocity),
            acceleration=window(self.acceleration),
            command=command,
            ts=ts,
        )


def _solve_dense(problem: _Problem) -> _Solution:
    """Reference per-step loop (module docstring): plant, controller, effects per sample."""
    plant, loop = problem.plant, problem.loop
    ts = loop.ts
    batch, n_samples, _ = problem.setpoint.shape
    masses = torch.as_tensor(plant.masses, dtype=DTYPE)
    b_q, b_v = ts**2 / (2.0 * masses), ts / masses
    a_c, b_c = loop.controller_a, loop.controller_b
    static_model = plant.static_disturbance
    dynamic, sensors = plant.dynamic_effects, plant.sensor_effects
    axes = torch.arange(N_AXES)
    z_index = torch.tensor([Z])

    def static_at(q: Tensor, k: int) -> Tensor:
        if static_model is None:
            return q.new_zeros(batch)
        return _evaluate_static(static_model, _gp_inputs(q[:, :2], problem.q_cm_true[:, k]))

    history = _History(plant.history_samples(ts))
    s0, d0 = problem.setpoint[:, 0], problem.force[:, 0]
    if problem.initial_state == "rest":
        x0 = torch.zeros(batch, N_AXES, loop.n_states, dtype=DTYPE)
        x0 = x0.index_copy(2, torch.tensor([0]), problem.reference0.unsqueeze(-1))
    else:
        # Settled at k = 0, including the effects' force and measurement error there.
        s_eff, d_eff = s0, d0
        x0 = loop.equilibrium(s_eff, d_eff, axes)
        for _ in range(200):
            q0 = x0[..., 0]
            f_fb0 = loop.feedback(x0[..., 2:], s_eff - q0, axes)
            probe = _History(history.length)
            probe.push(0, q0, x0[..., 1], torch.zeros_like(q0))
            probe.push_command(f_fb0 + problem.feedforward[:, 0])
            state0 = probe.state(problem.t, ts, with_command=True)
            f_eff0, g0 = (x[:, -1] for x in _effects(plant, state0))
            s_eff = s0 - g0
            d_eff = (d0 + f_eff0).index_add(-1, z_index, static_at(q0, 0).unsqueeze(-1))
            x_new = loop.equilibrium(s_eff, d_eff, axes)
            change = float((x_new - x0).detach().abs().max())
            x0 = x_new
            if change == 0.0:
                break
    q, v = x0[..., 0], x0[..., 1]
    x_c = x0[..., 2:].unsqueeze(-1)
    qs, vs, fbs, dists, effs, errs = [], [], [], [], [], []
    zero = torch.zeros_like(q)
    v_prev = v
    for k in range(n_samples):
        acc = (v - v_prev) / ts if k > 0 else zero
        history.push(k, q, v, acc)
        g = zero
        for effect in sensors:
            g = g + effect(history.state(problem.t, ts, with_command=False))[:, -1]
        error = problem.setpoint[:, k] - g - q
        f_fb = loop.feedback(x_c.squeeze(-1), error, axes)
        x_c = a_c @ x_c + (b_c * error.unsqueeze(-1)).unsqueeze(-1)
        history.push_command(f_fb + problem.feedforward[:, k])
        f_eff = zero
        if dynamic:
            state_k = history.state(problem.t, ts, with_command=True)
            for effect in dynamic:
                f_eff = f_eff + effect(state_k)[:, -1]
        f_dist = static_at(q, k)
        total = (f_fb + problem.force[:, k] + f_eff).index_add(-1, z_index, f_dist.unsqueeze(-1))
        qs.append(q), vs.append(v), fbs.append(f_fb), dists.append(f_dist)
        effs.append(f_eff), errs.append(g)
        v_prev = v
        q, v = q + ts * v + b_q * total, v + b_v * total
    return _Solution(
        q=torch.stack(qs, dim=1),
        v=torch.stack(vs, dim=1),
        f_fb=torch.stack(fbs, dim=1),
        f_dist=torch.stack(dists, dim=1),
        f_effects=torch.stack(effs, dim=1),
        measurement_error=torch.stack(errs, dim=1),
        info={"method": "dense", "passes": 1},
    )


def _solve(problem: _Problem, method: str, tol: float, max_iter: int, where: str) -> _Solution:
    if method not in ("fixed_point", "dense"):
        raise NapasError(f"{where}: method must be 'fixed_point' or 'dense', got {method!r}")
    solution = None
    if method == "fixed_point":
        solution = _solve_fixed_point(problem, tol, max_iter)
        if solution is None:
            names = [e.name for e in problem.plant.dynamic_effects + problem.plant.sensor_effects]
            warnings.warn(
                f"{where}: the fixed-point passes did not contract within {max_iter} passes "
                f"(effects {names}); falling back to the dense per-step simulation",
                RuntimeWarning,
                stacklevel=3,
            )
    if solution is None:
        solution = _solve_dense(problem)
    runaway = (solution.q - problem.setpoint).detach().abs().amax()
    if not bool(torch.isfinite(runaway)) or float(runaway) > 1.0:
        names = [e.name for e in problem.plant.dynamic_effects + problem.plant.sensor_effects]
        raise NapasError(
            f"{where}: the closed loop diverges (tracking error {float(runaway):.3g} m) with "
            f"effects {names}: the controller is unstable with this plant"
        )
    return solution


_LOOP_CACHE: dict[tuple[Any, ...], LiftedLoop] = {}
_LOOP_CACHE_SIZE = 8


def _lifted_loop(
    controller: StageController, plant: RigidBodyPlant, block_length: int, where: str
) -> LiftedLoop:
    """The (cached) lifted loop of ``controller`` on ``plant``; refuses an unstable loop.

    Stability is read off the closed-loop eigenvalues the lifted filter needs anyway; an
    unstable loop raises NapasError with the margins (:func:`check_stable`).
    """
    if not isinstance(controller, StageController):
        raise NapasError(
            f"{where}: controller must be a StageController, got {type(controller).__name__}"
        )
    key = (
        controller.fs,
        tuple((a.num.tobytes(), a.den.tobytes()) for a in controller.axes),
        tuple(plant.masses),
        int(block_length),
    )
    loop = _LOOP_CACHE.get(key)
    if loop is None:
        radius = max(
            float(np.max(np.abs(np.linalg.eigvals(a))))
            for a in closed_loop_matrices(controller, plant.masses)[0]
        )
        if radius >= 1.0:
            try:
                check_stable(controller, plant.masses)
            except NapasError as err:
                raise NapasError(f"{where}: refusing to simulate: {err}") from None
            raise NapasError(
                f"{where}: refusing to simulate: the closed loop is unstable with the plant "
                f"masses {plant.masses} (max |pole| {radius:.6g})"
            )
        loop = LiftedLoop(controller, plant.masses, block_length)
        if len(_LOOP_CACHE) >= _LOOP_CACHE_SIZE:
            _LOOP_CACHE.pop(next(iter(_LOOP_CACHE)))
        _LOOP_CACHE[key] = loop
    return loop


def _controller_meta(controller: StageController) -> dict[str, Any]:
    axis = controller.axes[0]
    return {
        "type": "PID + lead + 2nd-order low-pass per axis (napas_gpt.sim.control)",
        "bandwidth_hz": [a.bandwidth_hz for a in controller.axes],
        "fs": controller.fs,
        "masses": list(controller.masses),
        "integrator_ratio": axis.integrator_ratio,
        "lead_ratio": axis.lead_ratio,
        "lowpass_ratio": axis.lowpass_ratio,
        "lowpass_damping": axis.lowpass_damping,
    }


def _plant_of(plant: Twin | RigidBodyPlant, noise: bool, where: str) -> RigidBodyPlant:
    if isinstance(plant, Twin):
        return plant_from_twin(plant, noise=noise)
    if isinstance(plant, RigidBodyPlant):
        return plant
    raise NapasError(f"{where}: plant must be a Twin or RigidBodyPlant, got {type(plant).__name__}")


# ------------------------------------------------------------------------- public API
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
    initial_state: Literal["equilibrium", "rest"] = "equilibrium",
    z_reference: float = 0.0,
    method: Literal["fixed_point", "dense"] = "fixed_point",
    tol: float = 1e-12,
    max_iter: int = 50,
    block_length: int = DEFAULT_BLOCK_LENGTH,
) -> SimResult:
    """Simulate the 6-DOF closed loop (module docstring) for a batch of experiments.

    Args:
        reference: an x-y :class:`Trajectory` (z at ``z_reference``, rotations 0) or a
            6-DOF :class:`Reference` ((T x 6) or (B x T x 6)).
        controller: :func:`~napas_gpt.sim.control.design_controller` result; refused
            (NapasError with its margins) if unstable with the plant's true masses.
        plant: the "real" stage: a :class:`Twin` (its static effects, drift, sensors,
            dynamic/sensor effects) or a :class:`RigidBodyPlant`.
        feedforward: augmentation on top of the rigid-body feedforward: None, ``"oracle"``,
            a predictor file / loaded predictor / callable ``w -> F_hat``; or one per batch
            element (a sequence).
        seed: seeds noise, air-mount offsets and motion (per experiment streams).
        batch: number of experiments B (default: from the reference / feedforward list).
        noise: interferometer and pose-estimate noise on (a Twin plant only; a
            RigidBodyPlant brings its own noise levels).
        shared_noise: every batch element sees the same noise and air-mount motion (for
            comparing feedforwards on one realisation).
        rigid_body: add ``m a_ref + m g`` (design masses) to the feedforward.
        pose_offset: (6,) or (B x 6) air-mount offsets instead of random ones [m, rad].
        force_disturbance: extra exogenous wrench broadcastable to (B, T, 6) [N, N m].
        initial_state: ``"equilibrium"`` or ``"rest"`` (module docstring).
        z_reference: z level of a Trajectory reference [m].
        method: ``"fixed_point"`` (fast) or ``"dense"`` (per-step reference loop).
        tol: fixed-point tolerance on the position change [m].
        max_iter: fixed-point pass limit before falling back to ``"dense"``.
        block_length: lifted-filter block length L.

    Returns:
        :class:`SimResult` (torch tensors; ``to_log(meta, index)`` gives a log).

    Raises:
        NapasError: bad reference (shape, sampling, stage range), unstable controller,
            feedforward 'oracle' without a static disturbance, unreadable predictor file
            or one for another input layout, a diverging loop.

    Performance: the torch ops are small; on a busy 2-core host ``torch.set_num_threads(1)``
    was 30x faster than 2 threads (``docs/benchmarks.md``). The first call for a controller
    builds the lifted filter (~50 ms, cached for later calls).
    """
    where = "simulate"
    plant_model = _plant_of(plant, noise, where)
    ref = _as_reference(reference, z_reference, where)
    ref.validate(where)
    loop = _lifted_loop(controller, plant_model, block_length, where)
    if abs(ref.ts - 1.0 / controller.fs) > 1e-9 * ref.ts:
        raise NapasError(
            f"{where}: reference sampled at {1 / ref.ts:g} Hz but the controller runs at "
            f"{controller.fs:g} Hz"
        )
    specs = list(feedforward) if isinstance(feedforward, (list, tuple)) else None
    sizes = {len(specs)} if specs is not None else set()
    if ref.pos.ndim == 3:
        sizes.add(ref.pos.shape[0])
    if batch is not None:
        if int(batch) < 1:
            raise NapasError(f"{where}: batch must be >= 1, got {batch}")
        sizes.add(int(batch))
    sizes.discard(1)
    if len(sizes) > 1:
        raise NapasError(
            f"{where}: batch sizes disagree (reference / feedforward / batch): {sizes}"
        )
    n_batch = sizes.pop() if sizes else 1
    if specs is None:
        specs = [feedforward] * n_batch
    elif len(specs) == 1:
        specs = specs * n_batch
    if not (math.isfinite(tol) and tol > 0):
        raise NapasError(f"{where}: tol must be > 0 m, got {tol}")

    exogenous = _exogenous(
        ref,
        plant_model,
        n_batch,
        seed,
        shared_noise=shared_noise,
        pose_offset=pose_offset,
        force_disturbance=force_disturbance,
        where=where,
    )
    masses = torch.as_tensor(controller.masses, dtype=DTYPE)
    u_ff = exogenous.acc * masses if rigid_body else torch.zeros_like(exogenous.acc)
    gravity = torch.zeros(N_AXES, dtype=DTYPE)
    gravity[Z] = plant_model.masses[Z] * plant_model.gravity
    if rigid_body:
        u_ff = u_ff + gravity * (controller.masses[Z] / plant_model.masses[Z])
    cache: dict[int, tuple[StaticDisturbance, Any]] = {}
    ff_info = []
    ff_z = []
    for b, spec in enumerate(specs):
        f_z, info = _feedforward_z(spec, b, exogenous, plant_model, cache, where)
        ff_z.append(f_z)
        ff_info.append(info)
    u_ff = u_ff.index_add(-1, torch.tensor([Z]), torch.stack(ff_z).unsqueeze(-1))
    problem = _Problem(
        loop=loop,
        plant=plant_model,
        setpoint=exogenous.ref - exogenous.noise,
        force=u_ff + exogenous.force - gravity,
        feedforward=u_ff,
        q_cm_true=exogenous.q_cm_true,
        t=torch.as_tensor(ref.t, dtype=DTYPE),
        initial_state=_check_initial(initial_state, where),
        reference0=exogenous.ref[:, 0],
    )
    solution = _solve(problem, method, tol, max_iter, where)
    ood = [i.get("out_of_domain_fraction") for i in ff_info if "out_of_domain_fraction" in i]
    info = dict(solution.info)
    info.update({"seed": int(seed), "initial_state": initial_state, "block_length": block_length})
    if ood:
        info["gp_out_of_domain_fraction"] = max(ood)
    return SimResult(
        t=ref.t.copy(),
        ref=exogenous.ref,
        q=solution.q,
        q_meas=solution.q + exogenous.noise + solution.measurement_error,
        q_cm=exogenous.q_cm_meas,
        q_cm_true=exogenous.q_cm_true,
        f_fb=solution.f_fb,
        f_ff=u_ff,
        f_dist=solution.f_dist,
        f_effects=solution.f_effects,
        measurement_error=solution.measurement_error,
        constant_velocity=ref.constant_velocity.copy(),
        labels=[_feedforward_label(s) for s in specs],
        sample_rate=controller.fs,
        info=info,
        meta={
            "controller": _controller_meta(controller),
            "feedforward": ff_info,
            "twin_ground_truth": plant_model.ground_truth,
        },
    )


def _check_initial(initial_state: str, where: str) -> str:
    if initial_state not in ("equilibrium", "rest"):
        raise NapasError(
            f"{where}: initial_state must be 'equilibrium' or 'rest', got {initial_state!r}"
        )
    return initial_state


def replay(
    log: ClosedLoopLog,
    controller: StageController,
    plant_model: RigidBodyPlant,
    *,
    feedforward: Literal["logged", "rigid_body"] | Any = "logged",
    extra_effects: Sequence[DynamicEffect | SensorEffect] = (),
    initial_state: Literal["equilibrium", "rest"] = "equilibrium",
    method: Literal["fixed_point", "dense"] = "fixed_point",
    tol: float = 1e-12,
    max_iter: int = 50,
    block_length: int = DEFAULT_BLOCK_LENGTH,
) -> SimResult:
    """Re-simulate a logged experiment on a nominal model (module docstring).

    The log's reference, its pose estimate ``q_cm`` (used as the model's true pose) and,
    with ``feedforward="logged"``, its feedforward wrench are the exogenous inputs; the
    model adds no noise. ``"rigid_body"`` recomputes ``m a_ref + m g`` from the logged
    reference (second difference); a predictor (file / loaded / callable) adds the
    learned z feedforward on top of that. ``plant_model`` is typically
    :meth:`RigidBodyPlant.nominal` (``static_model=`` the learned ``F_dist_hat`` as a plant
    term); ``extra_effects`` are candidate effects added to it. Compare ``result.error``
    with ``log.error``; with trainable effect parameters the comparison is differentiable.
    """
    if not isinstance(log, ClosedLoopLog):
        raise NapasError(f"replay: expected a ClosedLoopLog, got {type(log).__name__}")
    where = f"replay({log.source})"
    if not isinstance(plant_model, RigidBodyPlant):
        raise NapasError(
            f"{where}: plant_model must be a RigidBodyPlant (see RigidBodyPlant.nominal)"
        )
    fs = log.sample_rate
    if abs(fs - controller.fs) > 1e-9 * fs:
        raise NapasError(
            f"{where}: log sampled at {fs:g} Hz but the controller runs at {controller.fs:g} Hz"
        )
    for name in ("ref", "q_cm", "f_ff"):
        if not np.all(np.isfinite(getattr(log, name))):
            raise NapasError(f"{where}: '{name}' has NaN samples; replay needs a gap-free log")
    model = RigidBodyPlant(
        masses=plant_model.masses,
        gravity=plant_model.gravity,
        static_disturbance=plant_model.static_disturbance,
        effects=list(plant_model.effects) + list(extra_effects),
        ground_truth=plant_model.ground_truth,
    )
    loop = _lifted_loop(controller, model, block_length, where)
    ts = 1.0 / fs
    n = len(log)
    t = np.arange(n) * ts
    acc = np.zeros_like(log.ref)
    acc[1:-1] = (log.ref[2:] - 2.0 * log.ref[1:-1] + log.ref[:-2]) / ts**2
    ref = torch.as_tensor(log.ref, dtype=DTYPE).unsqueeze(0)
    q_cm = torch.as_tensor(log.q_cm, dtype=DTYPE).unsqueeze(0)
    gravity = torch.zeros(N_AXES, dtype=DTYPE)
    gravity[Z] = model.masses[Z] * model.gravity
    ff_info: dict[str, Any]
    if isinstance(feedforward, str) and feedforward == "logged":
        u_ff = torch.as_tensor(log.f_ff, dtype=DTYPE).unsqueeze(0)
        ff_info = {"type": "logged"}
    else:
        masses = torch.as_tensor(controller.masses, dtype=DTYPE)
        u_ff = torch.as_tensor(acc, dtype=DTYPE).unsqueeze(0) * masses
        u_ff = u_ff + gravity * (controller.masses[Z] / model.masses[Z])
        ff_info = {"type": "rigid_body"}
        if not (isinstance(feedforward, str) and feedforward == "rigid_body"):
            mean, _ = predictor_function(feedforward)
            f_hat = _evaluate_static(mean, _gp_inputs(ref[0, :, :2], q_cm[0]))
            u_ff = u_ff.index_add(-1, torch.tensor([Z]), -f_hat.reshape(1, n, 1))
            ff_info = {"type": "rigid_body+gp"}
    problem = _Problem(
        loop=loop,
        plant=model,
        setpoint=ref,
        force=u_ff - gravity,
        feedforward=u_ff,
        q_cm_true=q_cm,
        t=torch.as_tensor(t, dtype=DTYPE),
        initial_state=_check_initial(initial_state, where),
        reference0=ref[:, 0],
    )
    solution = _solve(problem, method, tol, max_iter, where)
    phase = log.meta.get("constant_velocity")
    mask = np.zeros(n, dtype=bool)
    if isinstance(phase, list):
        for start, stop in phase:
            mask[int(start) : int(stop)] = True
    return SimResult(
        t=t,
        ref=ref,
        q=solution.q,
        q_meas=solution.q + solution.measurement_error,
        q_cm=q_cm,
        q_cm_true=q_cm,
        f_fb=solution.f_fb,
        f_ff=u_ff,
        f_dist=solution.f_dist,
        f_effects=solution.f_effects,
        measurement_error=solution.measurement_error,
        constant_velocity=mask,
        labels=["replay"],
        sample_rate=fs,
        info=dict(solution.info),
        meta={
            "controller": _controller_meta(controller),
            "feedforward": [ff_info],
            "replay_of": log.source,
            "twin_ground_truth": model.ground_truth,
        },
    )
