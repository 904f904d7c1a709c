r"""Kernels of the planar-motor z-disturbance GP (paper Section 3, eq. 9).

The paper's kernel on the 8-dimensional input :math:`\mathbf w` (x, y and six pose
inputs) is

.. math::

    k(\mathbf w, \mathbf w') = \sigma_1^2 \exp\Big(
        - \sum_{\nu=1}^{8} \frac{(w_\nu - w'_\nu)^2}{2 \lambda_{\nu,\mathrm{rbf}}^2}
        - \sum_{\nu=1}^{8} \frac{\sin^2\big(\pi (w_\nu - w'_\nu) / p_{\sin}\big)}
                                {2 \lambda_{\sin}^2}
    \Big)
    + \sum_{\nu=1}^{2} \sigma_{\nu,2}^2 (w_\nu - c_{\nu,\mathrm{lin}})(w'_\nu - c_{\nu,\mathrm{lin}}).

It is split into two :class:`gpytorch.kernels.Kernel` classes, one concept each:

* :class:`RBFPeriodicKernel` -- the first line (ARD RBF times a shared-period periodic
  term, with its own output scale :math:`\sigma_1^2`); ``periodic=False`` drops the sine
  term and gives the plain ARD RBF kernel.
* :class:`OffsetLinearKernel` -- the second line (a linear kernel with a per-dimension
  variance and offset), used on the x and y inputs.

:func:`build_kernel` composes the three structures of the paper (``rbf``, ``linear_rbf``,
``linear_rbf_periodic``, with 10, 14 and 16 hyperparameters including the Gaussian noise).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence

import gpytorch
import torch
from gpytorch.constraints import Interval, Positive
from gpytorch.kernels import Kernel
from gpytorch.priors import Prior
from torch import Tensor

from napas_gpt.errors import NapasError

__all__ = [
    "KERNEL_NAMES",
    "OffsetLinearKernel",
    "RBFPeriodicKernel",
    "build_kernel",
    "count_hyperparameters",
    "kernel_parts",
]

KERNEL_NAMES: tuple[str, ...] = ("rbf", "linear_rbf", "linear_rbf_periodic")


def _as_like(value: Tensor | float, like: Tensor) -> Tensor:
    # Straight to like's dtype: torch.as_tensor(1.7) would round through float32 first.
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def _get_hyperparameter(name: str, module: Kernel) -> Tensor:
    return getattr(module, name)


def _set_hyperparameter(name: str, module: Kernel, value: Tensor) -> None:
    setattr(module, name, value)


def _register_prior(kernel: Kernel, name: str, prior: Prior) -> None:
    """Register ``<name>_prior`` on the hyperparameter ``name`` (``partial`` s, not lambdas,
    keep the kernel picklable; gpytorch reads the closures' signatures)."""
    if not isinstance(prior, Prior):
        raise TypeError("Expected gpytorch.priors.Prior but got " + type(prior).__name__)
    kernel.register_prior(
        f"{name}_prior",
        prior,
        functools.partial(_get_hyperparameter, name),
        functools.partial(_set_hyperparameter, name),
    )


def _register_positive(
    kernel: Kernel,
    name: str,
    shape: tuple[int, ...],
    constraint: Interval | None,
    prior: Prior | None,
) -> None:
    """Register ``raw_<name>`` (zeros of ``shape``), its constraint (``Positive()`` by
    default) and the optional prior of the hyperparameter ``name``."""
    kernel.register_parameter(f"raw_{name}", torch.nn.Parameter(torch.zeros(shape)))
    kernel.register_constraint(f"raw_{name}", Positive() if constraint is None else constraint)
    if prior is not None:
        _register_prior(kernel, name, prior)


class _Hyperparameter:
    """Hyperparameter ``name`` stored as ``raw_<name>`` (gpytorch's convention): read
    ``constraint.transform(raw)``, set the inverse transform of the value cast straight to the
    raw dtype (no float32 round trip); no constraint: raw is the value. ``periodic``: only on
    ``RBFPeriodicKernel(periodic=True)`` (else AttributeError, so ``hasattr`` is False)."""

    def __init__(self, doc: str, *, periodic: bool = False) -> None:
        self.__doc__ = doc
        self.periodic = periodic

    def __set_name__(self, owner: type, name: str) -> None:
        self.name, self.raw = name, f"raw_{name}"

    def _constraint(self, kernel: Kernel) -> Interval | None:
        if self.periodic and not kernel.periodic:
            raise AttributeError(
                f"{self.name} is not defined for RBFPeriodicKernel(periodic=False)"
            )
        return getattr(kernel, f"{self.raw}_constraint", None)

    def __get__(self, kernel: Kernel | None, owner: type | None = None) -> Tensor:
        if kernel is None:
            return self  # type: ignore[return-value]
        constraint = self._constraint(kernel)
        raw = getattr(kernel, self.raw)
        return raw if constraint is None else constraint.transform(raw)

    def __set__(self, kernel: Kernel, value: Tensor | float) -> None:
        constraint = self._constraint(kernel)
        value = _as_like(value, getattr(kernel, self.raw))
        raw = value if constraint is None else constraint.inverse_transform(value)
        kernel.initialize(**{self.raw: raw})


class _UnbatchedKernel(Kernel):
    """A kernel evaluated by :meth:`_evaluate` (the full matrix, or its diagonal).

    ``last_dim_is_batch`` (deprecated in gpytorch >= 1.12, removed in 2.0) serves additive
    structure over the input dimensions, which these kernels do not have: it raises.
    """

    def forward(
        self,
        x1: Tensor,
        x2: Tensor,
        diag: bool = False,
        last_dim_is_batch: bool = False,
        **params,
    ) -> Tensor:
        if last_dim_is_batch:
            raise NotImplementedError(f"{type(self).__name__} does not support last_dim_is_batch")
        return self._evaluate(x1, x2, diag)

    def _evaluate(self, x1: Tensor, x2: Tensor, diag: bool) -> Tensor:  # pragma: no cover
        raise NotImplementedError


class RBFPeriodicKernel(_UnbatchedKernel):
    r"""ARD RBF kernel times a shared-period periodic kernel, with an output scale (eq. 9).

    .. math::

        k(\mathbf x, \mathbf x') = \sigma_1^2 \exp\Big(
            - \sum_{v=1}^{D} \frac{(x_v - x'_v)^2}{2 \lambda_v^2}
            - \sum_{v=1}^{D} \frac{\sin^2\big(\pi (x_v - x'_v)\, s_v / p\big)}{2 \lambda_{\sin}^2}
        \Big)

    with :math:`\sigma_1^2` = :attr:`outputscale` (``batch_shape``), :math:`\lambda_v` =
    :attr:`lengthscale` (``... x 1 x D`` with ARD, else ``... x 1 x 1``), **one** shared
    period :math:`p` = :attr:`period_length` and :math:`\lambda_{\sin}` =
    :attr:`periodic_lengthscale` (``... x 1 x 1``), and the fixed buffer :math:`s_v` =
    :attr:`input_scale` (``... x 1 x D``, default 1).

    This is the paper's parametrisation, *not* gpytorch's :class:`~gpytorch.kernels.PeriodicKernel`
    (:math:`\exp(-2 \sum_v \sin^2(\pi d_v/p)/\lambda)`, a period per dimension).

    **Physical units of the period.** The kernel sees standardised inputs
    :math:`z_v = (w_v - \mu_v)/s_v`, but the coil-array period :math:`p` is in metres: with
    :attr:`input_scale` = :math:`s` (:meth:`set_input_scale`) the sine term is
    :math:`\sin^2(\pi (z_v - z'_v) s_v / p) = \sin^2(\pi (w_v - w'_v) / p)`. The RBF
    lengthscales stay in standardised units.

    With ``periodic=False`` the sine term and its two parameters are not registered (so the
    hyperparameter counts are right): the ARD RBF kernel.

    **Cost.** No ``D x N x M`` intermediate: with :math:`\mathbf a = \mathbf x/\lambda`
    (centred) the RBF part is :math:`|\mathbf a|^2 + |\mathbf b|^2 - 2\mathbf a\cdot\mathbf b`,
    the periodic part :math:`\sum_v \sin^2(\theta_v - \theta'_v) = \tfrac12\big(D - F(\mathbf x)
    F(\mathbf x')^\top\big)`, :math:`F = [\cos 2\theta, \sin 2\theta]`, :math:`\theta_v = \pi x_v
    s_v / p`; both and :math:`\log\sigma_1^2` fold into one matmul of ``N x (3D + 2)``
    features, then one ``exp`` (backward: one product, two skinny matmuls). A squared distance
    rounded :math:`O(\epsilon |\mathbf a|^2)` below zero only scales :math:`k` by
    :math:`1 + O(10^{-14})` (no square root), so it is not clamped.

    :param ard_num_dims: ``D`` for separate RBF lengthscales; ``None`` shares one
        lengthscale (and one input scale) over all dimensions.
    :param periodic: include the periodic (sine) term.
    :param \*_prior, \*_constraint: optional prior and constraint (default ``Positive()``)
        of :math:`\sigma_1^2`, :math:`p` and :math:`\lambda_{\sin}`.
    :param kernel_kwargs: passed to :class:`gpytorch.kernels.Kernel` (``batch_shape``,
        ``active_dims``, ``lengthscale_prior``, ``lengthscale_constraint``).
    """

    has_lengthscale = True
    is_stationary = True

    def __init__(
        self,
        ard_num_dims: int | None = None,
        periodic: bool = True,
        outputscale_prior: Prior | None = None,
        outputscale_constraint: Interval | None = None,
        period_length_prior: Prior | None = None,
        period_length_constraint: Interval | None = None,
        periodic_lengthscale_prior: Prior | None = None,
        periodic_lengthscale_constraint: Interval | None = None,
        **kernel_kwargs,
    ) -> None:
        super().__init__(ard_num_dims=ard_num_dims, **kernel_kwargs)
        self.periodic = bool(periodic)
        batch_shape = self.batch_shape

        _register_positive(
            self, "outputscale", batch_shape, outputscale_constraint, outputscale_prior
        )

        # A buffer (fixed by the data standardisation) with the batch shape, so
        # Kernel.__getitem__/expand_batch, which index every buffer, keep working.
        num_scale_dims = 1 if ard_num_dims is None else ard_num_dims
        self.register_buffer("input_scale", torch.ones(*batch_shape, 1, num_scale_dims))

        if self.periodic:
            shape = (*batch_shape, 1, 1)
            _register_positive(
                self, "period_length", shape, period_length_constraint, period_length_prior
            )
            _register_positive(
                self,
                "periodic_lengthscale",
                shape,
                periodic_lengthscale_constraint,
                periodic_lengthscale_prior,
            )
        elif any(
            p is not None
            for p in (
                period_length_prior,
                period_length_constraint,
                periodic_lengthscale_prior,
                periodic_lengthscale_constraint,
            )
        ):
            raise ValueError("period/periodic-lengthscale options given with periodic=False")

    def _set_lengthscale(self, value: Tensor | float) -> None:
        # Override only to avoid gpytorch's float32 round trip of a Python float.
        value = _as_like(value, self.raw_lengthscale)
        self.initialize(raw_lengthscale=self.raw_lengthscale_constraint.inverse_transform(value))

    outputscale = _Hyperparameter(""":math:`\\sigma_1^2`, shape ``batch_shape``.""")
    period_length = _Hyperparameter(
        """Shared period :math:`p` in physical input units, shape ``... x 1 x 1``.""",
        periodic=True,
    )
    periodic_lengthscale = _Hyperparameter(
        """Shared :math:`\\lambda_{\\sin}`, shape ``... x 1 x 1``.""", periodic=True
    )

    # --- input scale -------------------------------------------------------------------
    def set_input_scale(self, scale: Tensor) -> None:
        r"""Set :math:`s` (the standardisation scale of the inputs, physical units per unit).

        :param scale: positive, finite, shape ``(D,)`` (or anything broadcastable to
            ``batch_shape x 1 x D``); a scalar applies to every dimension. With
            ``ard_num_dims`` set, ``D`` must equal it.
        """
        scale = torch.as_tensor(scale, dtype=self.input_scale.dtype, device=self.input_scale.device)
        if not bool(torch.isfinite(scale).all()) or not bool((scale > 0).all()):
            raise ValueError("input_scale must be positive and finite")
        num_dims = scale.shape[-1] if scale.dim() > 0 else self.input_scale.shape[-1]
        if self.ard_num_dims is not None and num_dims not in (1, self.ard_num_dims):
            raise ValueError(
                f"input_scale has {num_dims} dimensions but the kernel has "
                f"ard_num_dims={self.ard_num_dims}"
            )
        num_dims = max(num_dims, self.input_scale.shape[-1])
        # Re-assigning the registered buffer keeps it in state_dict and .to(); the shape may
        # grow from 1 to D for a kernel without ARD.
        self.input_scale = scale.expand(*self.batch_shape, 1, num_dims).clone()

    # --- evaluation --------------------------------------------------------------------
    def _evaluate(self, x1: Tensor, x2: Tensor, diag: bool) -> Tensor:
        if diag:
            return self._forward_diag(x1, x2)
        # One matmul of N x (3D + 2) features (class docstring, "Cost"), centred on the mean
        # of x1: |a|^2 + |b|^2 - 2 a.b loses digits far from the origin.
        shift = x1.mean(-2, keepdim=True)
        a = (x1 - shift).div(self.lengthscale)
        b = (x2 - shift).div(self.lengthscale)
        const = self.outputscale.log()[..., None, None] - 0.5 * a.pow(2).sum(-1, keepdim=True)
        left = [a, const, torch.ones_like(const)]
        right = [b, torch.ones_like(b[..., :1]), -0.5 * b.pow(2).sum(-1, keepdim=True)]
        if self.periodic:
            omega = self._angular_frequency()
            inv = self.periodic_lengthscale.pow(2).mul(4.0).reciprocal()
            t1 = x1.mul(omega)
            t2 = x2.mul(omega)
            left[1] = left[1] - x1.shape[-1] * inv
            left += [t1.cos().mul(inv), t1.sin().mul(inv)]
            right += [t2.cos(), t2.sin()]
        # In place: the matmul's backward needs only its inputs, exp's only its output.
        return _cat_last(left).matmul(_cat_last(right).transpose(-2, -1)).exp_()

    def _angular_frequency(self) -> Tensor:
        r""":math:`2\pi s_v / p`, shape ``... x 1 x D`` (or ``... x 1 x 1``)."""
        return self.input_scale.mul(2.0 * math.pi).div(self.period_length)

    def _forward_diag(self, x1: Tensor, x2: Tensor) -> Tensor:
        # Direct elementwise formula: only N x D work.
        exponent = (x1 - x2).div(self.lengthscale).pow(2).sum(-1).mul(-0.5)
        if self.periodic:
            half_angle = (x1 - x2).mul(self._angular_frequency()).mul(0.5)
            sin2_sum = half_angle.sin().pow(2).sum(-1)
            lam2 = self.periodic_lengthscale[..., 0].pow(2)
            exponent = exponent - sin2_sum.div(lam2.mul(2.0))
        return exponent.exp().mul(self.outputscale.unsqueeze(-1))


def _cat_last(parts: list[Tensor]) -> Tensor:
    """Concatenate along the last dim after broadcasting the batch dims (``torch.cat`` won't)."""
    batch = torch.broadcast_shapes(*(p.shape[:-2] for p in parts))
    return torch.cat([p.expand(*batch, *p.shape[-2:]) for p in parts], dim=-1)


class OffsetLinearKernel(_UnbatchedKernel):
    r"""Linear kernel with a per-dimension variance and offset (second line of eq. 9).

    .. math::

        k(\mathbf x, \mathbf x') = \sum_{v=1}^{D} \sigma_v^2 (x_v - c_v)(x'_v - c_v)
        = \big((\mathbf x - \mathbf c) \odot \boldsymbol\sigma\big)
          \big((\mathbf x' - \mathbf c) \odot \boldsymbol\sigma\big)^\top

    with :math:`\sigma_v^2` = :attr:`variance` (positive) and :math:`c_v` = :attr:`offset`
    (unconstrained), both ``... x 1 x num_dims``; ``num_dims=1`` shares them over all input
    dimensions. The model uses it on x and y (``active_dims=(0, 1)``).

    :param num_dims: number of (active) input dimensions with their own variance and offset.
    :param variance_prior, variance_constraint, offset_prior: optional prior / constraint
        (default ``Positive()``) of :math:`\sigma_v^2`, prior of :math:`c_v`.
    :param kernel_kwargs: passed to :class:`gpytorch.kernels.Kernel` (``batch_shape``,
        ``active_dims``).
    """

    has_lengthscale = False

    def __init__(
        self,
        num_dims: int,
        variance_prior: Prior | None = None,
        variance_constraint: Interval | None = None,
        offset_prior: Prior | None = None,
        **kernel_kwargs,
    ) -> None:
        if int(num_dims) < 1:
            raise ValueError(f"num_dims must be >= 1, got {num_dims}")
        if "ard_num_dims" in kernel_kwargs:
            raise TypeError("OffsetLinearKernel takes num_dims, not ard_num_dims")
        # ard_num_dims drives gpytorch's debug shape check; a shared (num_dims=1) parameter
        # broadcasts over any D, so leave it unset then.
        super().__init__(ard_num_dims=int(num_dims) if num_dims > 1 else None, **kernel_kwargs)
        self.num_dims = int(num_dims)
        batch_shape = self.batch_shape
        shape = (*batch_shape, 1, self.num_dims)
        _register_positive(self, "variance", shape, variance_constraint, variance_prior)
        # Unconstrained: raw_offset *is* the offset (raw_ + property, like ConstantMean).
        self.register_parameter("raw_offset", torch.nn.Parameter(torch.zeros(shape)))
        if offset_prior is not None:
            _register_prior(self, "offset", offset_prior)

    offset = _Hyperparameter(""":math:`c_v` (unconstrained), shape ``... x 1 x num_dims``.""")
    variance = _Hyperparameter(""":math:`\\sigma_v^2`, shape ``... x 1 x num_dims``.""")

    def _evaluate(self, x1: Tensor, x2: Tensor, diag: bool) -> Tensor:
        if self.num_dims > 1 and x1.shape[-1] != self.num_dims:
            raise RuntimeError(
                f"OffsetLinearKernel(num_dims={self.num_dims}) got inputs with "
                f"{x1.shape[-1]} dimensions"
            )
        root_var = self.variance.sqrt()
        u1 = (x1 - self.offset).mul(root_var)
        u2 = (x2 - self.offset).mul(root_var)
        if diag:
            return u1.mul(u2).sum(-1)
        return u1.matmul(u2.transpose(-2, -1))


def log_positive() -> Positive:
    """A positive constraint on the log scale: ``value = exp(raw)``.

    gpytorch's default (softplus) is the identity for large values, so Adam moves a long
    lengthscale by about ``lr`` per step. The pose inputs' lengthscales drift far along a
    flat ridge of the likelihood (the frame-coupling and tilt terms are nearly linear in
    the pose): on the log scale Adam covers that in relative steps (it converges in about
    a third of the steps, to a better optimum; ``docs/benchmarks.md``).
    """
    return Positive(transform=torch.exp, inv_transform=torch.log)


def build_kernel(
    name: str,
    num_dims: int = 8,
    linear_dims: Sequence[int] = (0, 1),
    dtype: torch.dtype = torch.float64,
) -> Kernel:
    """Build one of the paper's kernel structures (:data:`KERNEL_NAMES`).

    * ``rbf``: :class:`RBFPeriodicKernel` (ARD over ``num_dims``, ``periodic=False``),
      lengthscales and outputscale on the log scale (:func:`log_positive`).
    * ``linear_rbf``: :class:`OffsetLinearKernel` on ``linear_dims`` + ``rbf``.
    * ``linear_rbf_periodic``: the same with ``periodic=True`` -- eq. 9.

    With a Gaussian likelihood: 10, 14 and 16 hyperparameters (``num_dims=8``, two linear
    dimensions). ``dtype``: float64 by default (the whole GP runs in double).

    :raises NapasError: unknown ``name``.
    """
    if name not in KERNEL_NAMES:
        raise NapasError(f"unknown kernel {name!r}; valid kernels: {', '.join(KERNEL_NAMES)}")
    linear_dims = tuple(int(d) for d in linear_dims)
    rbf = RBFPeriodicKernel(
        ard_num_dims=num_dims,
        periodic=name == "linear_rbf_periodic",
        lengthscale_constraint=log_positive(),
        outputscale_constraint=log_positive(),
    )
    if name == "rbf":
        kernel: Kernel = rbf
    else:
        kernel = OffsetLinearKernel(len(linear_dims), active_dims=linear_dims) + rbf
    return kernel.to(dtype=dtype)


def count_hyperparameters(model_or_kernel: torch.nn.Module) -> int:
    """Number of scalar trainable hyperparameters (shared ones once, frozen ones not)."""
    return sum(p.numel() for p in model_or_kernel.parameters() if p.requires_grad)


def kernel_parts(
    kernel: gpytorch.kernels.Kernel,
) -> tuple[RBFPeriodicKernel, OffsetLinearKernel | None]:
    """The RBF(xPeriodic) part and the optional linear part of a :func:`build_kernel` kernel."""
    parts: Iterable = (
        kernel.kernels if isinstance(kernel, gpytorch.kernels.AdditiveKernel) else (kernel,)
    )
    rbf = linear = None
    for k in parts:
        if isinstance(k, RBFPeriodicKernel):
            rbf = k
        elif isinstance(k, OffsetLinearKernel):
            linear = k
    if rbf is None:
        raise NapasError("kernel has no RBFPeriodicKernel part")
    return rbf, linear
