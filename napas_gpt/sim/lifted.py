r"""The six per-axis LTI closed loops, filtered in blocks (lifted state space) in torch.

Per axis the loop is ``x[k+1] = A x[k] + B [s; d]``, ``[q; v; u_fb] = C x + D [s; d]`` with
the inputs ``s = r - n - g`` (what the controller is told the position should be) and
``d`` (every force except feedback), state ``x = [q, v, x_C]`` (plant, controller states).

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
``max_k ||A^k|| ~ 2e5``, which ruins products of its powers); ``tests/sim`` checks it
against a 40-digit recursion and python-control.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg
import torch
from numpy.typing import NDArray
from torch import Tensor

from napas_gpt.constants import AXIS_NAMES
from napas_gpt.effects import DTYPE
from napas_gpt.errors import NapasError
from napas_gpt.sim.control import StageController, check_stable

__all__ = [
    "DEFAULT_BLOCK_LENGTH",
    "LiftedLoop",
    "closed_loop_matrices",
    "lifted_loop",
    "real_modal_form",
]

N_AXES = len(AXIS_NAMES)

#: Samples per block of the lifted filter: the Toeplitz matmul grows with L, the scan
#: depth with log(T / L); 32 is near the optimum for 2-80k samples on a 2-core CPU.
DEFAULT_BLOCK_LENGTH = 32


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


_LOOP_CACHE: dict[tuple[Any, ...], LiftedLoop] = {}
_LOOP_CACHE_SIZE = 8


def lifted_loop(
    controller: StageController, masses: Sequence[float], block_length: int, where: str
) -> LiftedLoop:
    """The (cached) lifted loop of ``controller`` on a plant of ``masses``; refuses an unstable loop.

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
        tuple(masses),
        int(block_length),
    )
    loop = _LOOP_CACHE.get(key)
    if loop is None:
        radius = max(
            float(np.max(np.abs(np.linalg.eigvals(a))))
            for a in closed_loop_matrices(controller, masses)[0]
        )
        if radius >= 1.0:
            try:
                check_stable(controller, masses)
            except NapasError as err:
                raise NapasError(f"{where}: refusing to simulate: {err}") from None
            raise NapasError(
                f"{where}: refusing to simulate: the closed loop is unstable with the plant "
                f"masses {masses} (max |pole| {radius:.6g})"
            )
        loop = LiftedLoop(controller, masses, block_length)
        if len(_LOOP_CACHE) >= _LOOP_CACHE_SIZE:
            _LOOP_CACHE.pop(next(iter(_LOOP_CACHE)))
        _LOOP_CACHE[key] = loop
    return loop
