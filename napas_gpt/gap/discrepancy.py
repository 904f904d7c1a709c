r"""Discrepancy model: where in signal space the unexplained gap lives.

After the candidate library and the noise floor, part of an axis's equivalent force may
still be unexplained. An ARD Gaussian process fitted to that *remaining* equivalent force
:math:`r` (per axis, in N or N m) over the motion signals :math:`\mathbf u` (position,
velocity, acceleration, commanded force, time; :func:`motion_features`) says *which*
signals it depends on ("x position and time"), which points the user to the missing
physics, and how much of it a smooth function of those signals explains on held-out data.

Model (float64, standardised coordinates)
    :math:`z_j = (u_j - \mu_j)/s_j` with the mean and standard deviation of feature
    :math:`j` on the training subset, :math:`y = (r - \mu_r)/s_r`, and

    .. math::

        y = c + f(\mathbf z) + \varepsilon, \qquad
        f \sim \mathcal{GP}\Big(0,\ \sigma_f^2 \exp\big(-\tfrac12
            \textstyle\sum_j (z_j - z'_j)^2/\ell_j^2\big)\Big), \qquad
        \varepsilon \sim N(0, \sigma_n^2),

    the project's ARD RBF kernel (:func:`napas_gpt.gp.kernels.build_kernel` ``"rbf"``: one
    matmul per evaluation, log-scale lengthscales and output scale), a gpytorch
    :class:`~gpytorch.means.ConstantMean` :math:`c` and
    :class:`~gpytorch.likelihoods.GaussianLikelihood` with :math:`\sigma_n^2 \ge`
    :data:`NOISE_LOWER_BOUND` (1 % of the residual's standard deviation: keeps the
    Cholesky well conditioned at 2 kHz, where neighbouring samples are near duplicates).
    The hyperparameters maximise the exact log marginal likelihood per point
    (:func:`napas_gpt.gp.mll.exact_mll`, the normalisation of gpytorch's
    ``ExactMarginalLogLikelihood``) by Adam (:data:`LEARNING_RATE`) for a fixed number of
    steps. The posterior mean :math:`m(\mathbf z_*) = c + k(\mathbf z_*, Z)\,\boldsymbol\alpha`,
    :math:`\boldsymbol\alpha = (K + \sigma_n^2 I)^{-1}(\mathbf y - c)`, predicts the test
    part.

Subsets
    An exact GP costs :math:`O(N^3)` per step, so at most ``max_points`` training rows are
    used. They are a seeded *random* subsample, not the first rows: at 2 kHz neighbouring
    samples are strongly autocorrelated, and a contiguous block would cover one motion
    only (one position range, one time range), so neither relevance nor the test score
    would mean anything. The hyperparameters are fitted on a random ``fit_points``-row
    part of that subsample (default 500, a 64th of the cost per step of 2000 rows) and
    the posterior mean then conditions on all ``max_points`` rows with them: the
    likelihood's optimum and the top feature move little with the subset size (the warm
    start of :class:`napas_gpt.gp.train.TrainConfig` rests on the same observation).

Threads
    The fit runs on one torch thread (restored afterwards), as the inducing-point screen
    of :mod:`napas_gpt.gp.selection` does: on a shared, loaded machine the threads of
    these small products wait on each other more than they gain.

Relevance
    In standardised units the inverse lengthscale :math:`1/\ell_j` is the sensitivity
    scale of :math:`f` to feature :math:`j` (the function changes by about
    :math:`\sigma_f` when :math:`z_j` moves by :math:`\ell_j`, i.e. when :math:`u_j` moves
    by :math:`\ell_j s_j`); standardising first makes the features comparable, whatever
    their units. :math:`\rho_j = (1/\ell_j) / \sum_k (1/\ell_k)` is reported, summing to 1
    (0 for constant features, which are dropped from the kernel). It is *indicative*:
    ARD spreads relevance over correlated features, and along a planned path position
    and time (and velocity and acceleration) are correlated, so an effect of x may show
    partly as "time" and vice versa; a feature the effect does not depend on can keep a
    moderate relevance when the likelihood is flat in its lengthscale; and relevance says
    nothing about how *much* is explained -- read it with :attr:`DiscrepancyFit.explained_pct`:
    near 0 % it is meaningless (on a pure-noise residual it lands on arbitrary features).

Time
    ``t`` is the time within each log (:attr:`Signals.t`): with the test part taken from
    another log, a "time" effect is one that repeats in time since each log's start
    (warm-up, heating), not a drift across logs.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import gpytorch
import numpy as np
import torch
from numpy.typing import NDArray

from napas_gpt.arrays import FloatArray
from napas_gpt.errors import NapasError
from napas_gpt.gap.signals import Signals
from napas_gpt.gp.kernels import build_kernel
from napas_gpt.gp.mll import cholesky_with_jitter, exact_mll
from napas_gpt.gp.sparse import adam_loop
from napas_gpt.threads import torch_threads

DTYPE = torch.float64

__all__ = [
    "FEATURE_UNITS",
    "MIN_ROWS",
    "DiscrepancyFit",
    "fit_discrepancy",
    "motion_features",
]

#: Features of :func:`motion_features` and their units.
FEATURE_UNITS: dict[str, str] = {
    "x": "m",
    "y": "m",
    "z": "m",
    "vx": "m/s",
    "vy": "m/s",
    "vz": "m/s",
    "ax": "m/s^2",
    "ay": "m/s^2",
    "az": "m/s^2",
    "f_x": "N",
    "f_y": "N",
    "f_z": "N",
    "t": "s",
}
#: Fewest training (and test) rows: below this neither a lengthscale nor a test score
#: means anything.
MIN_ROWS = 50
#: Lower bound of the noise variance in standardised target units (noise std >= 1 % of
#: the residual's std).
NOISE_LOWER_BOUND = 1e-4
#: Adam step size on the log-scale hyperparameters.
LEARNING_RATE = 0.1
#: Initial noise variance in standardised target units: halfway between "all signal"
#: and "all noise", so neither outcome is favoured by the start.
_INITIAL_NOISE = 0.5
#: Test rows per posterior-mean chunk (a chunk x max_points kernel block at a time).
_PREDICT_CHUNK = 4096


@dataclass
class DiscrepancyFit:
    r"""The discrepancy GP of one axis (module docstring).

    Attributes:
        axis: the axis whose remaining equivalent force was fitted ("x" .. "rz").
        features: feature names, in column order.
        relevance: feature -> normalised inverse ARD lengthscale in standardised units,
            summing to 1 over the features (all 0 when nothing was fitted: flat residual
            or all features constant); indicative only (module docstring).
        lengthscale: feature -> ARD lengthscale in the feature's own units
            (:math:`\ell_j s_j`); ``inf`` for constant features (dropped) and when
            nothing was fitted.
        explained_pct: :math:`100\,(1 - \mathrm{SSE}_{test}/\mathrm{SS}_{test})` of the
            posterior mean on the test part, SS about the test part's own mean. The raw
            value: negative when the model predicts worse than the test mean (nothing
            learnable, or a train/test mismatch); clip it for display, not here. 0 when
            nothing was fitted or the test residual is flat.
        n_train: training rows the posterior conditions on (after the subsample);
        n_fit: rows the hyperparameters were fitted on (a part of those);
        n_test: test rows predicted.
        noise_std: fitted likelihood noise std, in the residual's units [N or N m]
            (when nothing was fitted: the residual's std, 0 for a flat one).
        seconds: wall time of the fit and the test prediction [s].
    """

    axis: str
    features: list[str]
    relevance: dict[str, float]
    lengthscale: dict[str, float]
    explained_pct: float
    n_train: int
    n_fit: int
    n_test: int
    noise_std: float
    seconds: float

    @property
    def ranked(self) -> list[tuple[str, float]]:
        """(feature, relevance), most relevant first."""
        return sorted(self.relevance.items(), key=lambda kv: -kv[1])

    def to_dict(self) -> dict:
        """Plain JSON-ready types (an infinite lengthscale is written as None)."""
        out = asdict(self)
        out["lengthscale"] = {
            k: (v if math.isfinite(v) else None) for k, v in self.lengthscale.items()
        }
        return out


class _DiscrepancyGP(torch.nn.Module):
    """ConstantMean + ARD RBF (with output scale) + Gaussian likelihood, in z units."""

    def __init__(self, z: torch.Tensor, y: torch.Tensor) -> None:
        super().__init__()
        d = z.shape[1]
        self.z, self.y = z, y
        self.mean_module = gpytorch.means.ConstantMean().to(DTYPE)
        self.covar_module = build_kernel("rbf", num_dims=d, dtype=DTYPE)
        self.likelihood = gpytorch.likelihoods.GaussianLikelihood(
            noise_constraint=gpytorch.constraints.GreaterThan(NOISE_LOWER_BOUND)
        ).to(DTYPE)
        # Start with sqrt(d) lengthscales: the squared distance of two standardised
        # points is ~2 d, so the initial kernel is neither diagonal nor constant.
        self.covar_module.lengthscale = torch.full((1, d), math.sqrt(d), dtype=DTYPE)
        self.covar_module.outputscale = 1.0 - _INITIAL_NOISE
        self.likelihood.noise = _INITIAL_NOISE

    def noise_variance(self) -> torch.Tensor:
        return self.likelihood.noise.reshape(())

    def constant(self) -> torch.Tensor:
        return self.mean_module.constant.reshape(())

    def loss(self) -> torch.Tensor:
        """Negative exact log marginal likelihood per point."""
        K = self.covar_module(self.z, self.z).to_dense()
        return -exact_mll(K, self.y - self.constant(), self.noise_variance())

    @torch.no_grad()
    def predict(self, z_test: torch.Tensor) -> torch.Tensor:
        """Posterior mean at ``z_test`` (standardised target units)."""
        K = self.covar_module(self.z, self.z).to_dense()
        K.diagonal().add_(self.noise_variance())
        L, _ = cholesky_with_jitter(K)
        alpha = torch.cholesky_solve((self.y - self.constant()).unsqueeze(-1), L).squeeze(-1)
        parts = [
            self.covar_module(z_test[i : i + _PREDICT_CHUNK], self.z).to_dense() @ alpha
            for i in range(0, z_test.shape[0], _PREDICT_CHUNK)
        ]
        return torch.cat(parts) + self.constant()


def _check(
    axis: str,
    features_train: np.ndarray,
    residual_train: np.ndarray,
    features_test: np.ndarray,
    residual_test: np.ndarray,
    names: Sequence[str],
    max_points: int,
    fit_points: int,
    iterations: int,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    where = f"discrepancy model ({axis})"
    arrays = []
    for label, value, ndim in (
        ("training features", features_train, 2),
        ("training residual", residual_train, 1),
        ("test features", features_test, 2),
        ("test residual", residual_test, 1),
    ):
        a = np.asarray(value, dtype=np.float64)
        if a.ndim != ndim:
            raise NapasError(f"{where}: {label} must be {ndim}-D, got shape {a.shape}")
        if not np.isfinite(a).all():
            bad = int(
                np.count_nonzero(~np.isfinite(a).all(axis=-1) if ndim == 2 else ~np.isfinite(a))
            )
            raise NapasError(
                f"{where}: {label} has {bad} non-finite rows (select valid samples first)"
            )
        arrays.append(a)
    u, r, u_test, r_test = arrays
    d = len(names)
    if u.shape[1] != d or u_test.shape[1] != d:
        raise NapasError(
            f"{where}: {d} feature names but {u.shape[1]} training / {u_test.shape[1]} test columns"
        )
    if len(set(names)) != d:
        raise NapasError(f"{where}: feature names must be unique, got {list(names)}")
    if len(u) != len(r) or len(u_test) != len(r_test):
        raise NapasError(
            f"{where}: features and residual differ in length "
            f"(train {len(u)} vs {len(r)}, test {len(u_test)} vs {len(r_test)})"
        )
    if len(u) < MIN_ROWS or len(u_test) < MIN_ROWS:
        raise NapasError(
            f"{where}: needs at least {MIN_ROWS} training and test rows, "
            f"got {len(u)} and {len(u_test)}"
        )
    if min(max_points, fit_points) < MIN_ROWS or iterations < 0:
        raise NapasError(
            f"{where}: needs max_points and fit_points >= {MIN_ROWS} and iterations >= 0, "
            f"got {max_points}, {fit_points} and {iterations}"
        )
    return u, r, u_test, r_test


def _nested_subsample(
    n: int, max_points: int, fit_points: int, seed: int
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The rows the posterior conditions on and, as indices into those, the rows the
    hyperparameters are fitted on: one seeded permutation of ``n`` rows, its first
    ``max_points`` and the first ``fit_points`` of those (nested; both in time order)."""
    order = np.random.default_rng(seed).permutation(n)[:max_points]
    keep = np.sort(order)
    return keep, np.searchsorted(keep, np.sort(order[:fit_points]))


def _fit_gp(
    z: torch.Tensor,
    y: torch.Tensor,
    fit_rows: NDArray[np.intp],
    z_test: torch.Tensor,
    iterations: int,
    label: str,
) -> tuple[FloatArray, FloatArray, float]:
    """Hyperparameters by Adam on the ``fit_rows``, posterior conditioned on all rows: its
    mean at ``z_test``, the ARD lengthscales and the noise variance (standardised units).
    A failed fit raises one line starting with ``label``."""
    model = _DiscrepancyGP(z[fit_rows], y[fit_rows])
    try:
        with torch_threads(1):  # module docstring, "Threads"
            adam_loop(model, model.loss, iterations, LEARNING_RATE, label=label, progress=False)
            model.z, model.y = z, y  # condition on all max_points rows
            pred = model.predict(z_test).numpy()
    except NapasError as err:
        msg = str(err)
        raise NapasError(msg if msg.startswith(label) else f"{label}: {msg}") from None
    with torch.no_grad():
        ell = model.covar_module.lengthscale.reshape(-1).numpy().copy()
        return pred, ell, float(model.noise_variance())


def _relevance(
    ell: FloatArray, scale: FloatArray, active: NDArray[np.bool_], names: list[str]
) -> tuple[dict[str, float], dict[str, float]]:
    r"""Per feature, the relevance :math:`\rho_j = (1/\ell_j) / \sum_k (1/\ell_k)` and the
    lengthscale in its own units :math:`\ell_j s_j` (``ell``: of the ``active`` features,
    standardised); 0 and ``inf`` for the others (module docstring, "Relevance")."""
    inv = 1.0 / ell
    relevance, lengthscale = dict.fromkeys(names, 0.0), dict.fromkeys(names, math.inf)
    for k, j in enumerate(np.flatnonzero(active)):
        relevance[names[j]] = float(inv[k] / inv.sum())
        lengthscale[names[j]] = float(ell[k] * scale[j])
    return relevance, lengthscale


def fit_discrepancy(
    features_train: np.ndarray,
    residual_train: np.ndarray,
    features_test: np.ndarray,
    residual_test: np.ndarray,
    names: Sequence[str],
    *,
    axis: str,
    max_points: int = 2000,
    fit_points: int = 500,
    iterations: int = 60,
    seed: int = 0,
) -> DiscrepancyFit:
    """Fit the discrepancy GP of one axis and score it on the test part (module docstring).

    Args:
        features_train: (n, d) motion signals of the training part (valid samples only),
            e.g. from :func:`motion_features`.
        residual_train: (n,) remaining equivalent force of ``axis`` there [N or N m].
        features_test, residual_test: the same on the test part (m rows, all predicted).
        names: the d feature names.
        axis: the axis name, for the result and messages.
        max_points: most training rows the posterior conditions on (a seeded random
            subsample; module docstring).
        fit_points: most of those rows the hyperparameters are fitted on (a random part;
            ``>= max_points``: all of them).
        iterations: Adam steps on the marginal likelihood (on the ``fit_points`` rows).
        seed: seed of the subsamples, the only random choice (the fit itself is
            deterministic; the global torch RNG is not touched).

    Returns:
        :class:`DiscrepancyFit`. A flat residual (zero variance on the training subset)
        or all-constant features: nothing is trained, relevance all 0, explained 0.

    Raises:
        NapasError: non-finite or mis-shaped inputs, fewer than :data:`MIN_ROWS` rows, or
            a failed fit -- one line naming the axis.
    """
    t0 = time.perf_counter()
    names = [str(n) for n in names]
    u, r, u_test, r_test = _check(
        axis, features_train, residual_train, features_test, residual_test, names,
        max_points, fit_points, iterations,
    )  # fmt: skip
    keep, fit_rows = _nested_subsample(len(u), max_points, fit_points, seed)
    u, r = u[keep], r[keep]
    n = len(u)
    mu, s = u.mean(axis=0), u.std(axis=0)
    # Constant up to rounding (np.std of a constant column can be ~1e-18, not 0).
    active = s > 1e-10 * np.maximum(np.abs(mu), np.finfo(np.float64).tiny)
    r_mean, r_std = float(r.mean()), float(r.std())
    if not active.any() or not r_std > 1e-12 * max(abs(r_mean), np.finfo(np.float64).tiny):
        zero, inf = dict.fromkeys(names, 0.0), dict.fromkeys(names, math.inf)
        return DiscrepancyFit(
            axis, names, zero, inf, 0.0, n, 0, len(u_test), r_std, time.perf_counter() - t0
        )

    def to_z(a: FloatArray) -> torch.Tensor:
        return torch.as_tensor((a[:, active] - mu[active]) / s[active], dtype=DTYPE)

    y = torch.as_tensor((r - r_mean) / r_std, dtype=DTYPE)
    label = f"discrepancy model ({axis})"
    pred, ell, noise_var = _fit_gp(to_z(u), y, fit_rows, to_z(u_test), iterations, label)
    pred = pred * r_std + r_mean
    ss = float(np.sum((r_test - r_test.mean()) ** 2))
    explained = 100.0 * (1.0 - float(np.sum((r_test - pred) ** 2)) / ss) if ss > 0 else 0.0
    relevance, lengthscale = _relevance(ell, s, active, names)
    return DiscrepancyFit(
        axis=axis,
        features=names,
        relevance=relevance,
        lengthscale=lengthscale,
        explained_pct=explained,
        n_train=n,
        n_fit=len(fit_rows),
        n_test=len(u_test),
        noise_std=math.sqrt(noise_var) * r_std,
        seconds=time.perf_counter() - t0,
    )


def motion_features(signals: Signals) -> tuple[FloatArray, list[str]]:
    """The motion signals of a log as a (T x 13) feature matrix and its names.

    Columns (:data:`FEATURE_UNITS`): measured position x, y, z [m] (:attr:`Signals.q`);
    velocity vx, vy, vz [m/s] (:attr:`Signals.velocity`: of the measured pose, low-passed
    at :data:`~napas_gpt.gap.signals.VELOCITY_LOWPASS_HZ` before differencing, else of the
    reference); acceleration ax, ay, az [m/s^2], the central difference (``np.gradient``)
    of that velocity -- the measured motion, not the plan, since an unmodelled effect acts
    on where the stage is; commanded force f_x, f_y, f_z [N] (:attr:`Signals.f_cmd`,
    f_fb + f_ff); time t [s] (:attr:`Signals.t`: drifts, heating).

    Rows are all samples; select the valid ones (and the train/test parts) before
    :func:`fit_discrepancy`, which rejects non-finite rows.
    """
    vel = np.asarray(signals.velocity, dtype=np.float64)[:, :3]
    acc = np.gradient(vel, signals.ts, axis=0) if len(vel) > 1 else np.zeros_like(vel)
    u = np.column_stack(
        [
            np.asarray(signals.q, dtype=np.float64)[:, :3],
            vel,
            acc,
            np.asarray(signals.f_cmd, dtype=np.float64)[:, :3],
            np.asarray(signals.t, dtype=np.float64),
        ]
    )
    return u, list(FEATURE_UNITS)
