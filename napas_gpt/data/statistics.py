"""Statistics of a dataset that later stages read: repeatability, the training-domain box
and the output bound.

They live here, below the GP and the exporters, because they are properties of the
measured data: the GP runner reports the repeatability, the exporter writes the box and
the bound into every predictor.
"""

from __future__ import annotations

import math

import numpy as np

from napas_gpt.data.dataset import GridDataset
from napas_gpt.errors import NapasError

#: Default widening of the training box on each side, in RBF lengthscales per input.
DOMAIN_MARGIN_LENGTHSCALES = 0.25

#: Default output bound of an exported predictor, in multiples of max |y_train|.
CLAMP_FACTOR = 5.0


def repeat_deviation(ds: GridDataset, a: int = 0, b: int = 1) -> float:
    """Mean absolute deviation of y between two repetitions of the same grid (N).

    The paper reports 0.46 N for NAPAS. Points are matched by their commanded x-y location
    (rounded to 0.1 mm) so it works on measured data with position noise too.
    """

    def by_xy(e: int) -> dict[tuple[int, int], float]:
        m = ds.experiment == e
        keys = np.round(ds.w[m, :2] * 1e4).astype(np.int64)
        return {(int(k[0]), int(k[1])): float(v) for k, v in zip(keys, ds.y[m])}

    ya, yb = by_xy(a), by_xy(b)
    common = sorted(set(ya) & set(yb))
    if not common:
        raise NapasError(f"repetitions {a} and {b} share no grid points")
    return float(np.mean([abs(ya[k] - yb[k]) for k in common]))


def noise_std_from_repetitions(ds: GridDataset) -> float:
    """Noise std estimated from repeated grids, valid on measured data too:
    y_a - y_b at the same grid point has variance 2 sigma_e^2 (plus pose-driven change,
    so this is an upper bound on the pure measurement noise). NaN for one repetition."""
    exps = ds.experiments.tolist()
    if len(exps) < 2:
        return float("nan")
    # MAD of a difference of two N(0, s^2) is 2 s / sqrt(pi)
    mads = [repeat_deviation(ds, a, b) for a, b in zip(exps[:-1], exps[1:])]
    return float(np.mean(mads) * np.sqrt(np.pi) / 2.0)


def training_domain(
    train_w: np.ndarray,
    lengthscale: np.ndarray | None = None,
    margin: float = DOMAIN_MARGIN_LENGTHSCALES,
) -> tuple[np.ndarray, np.ndarray]:
    """The out-of-domain box: training inputs' min / max, widened by ``margin`` lengthscales.

    The bare min / max box of the coil/metrology pose is a few um wide, and every new
    air-mount offset falls outside it in some input, although the GP's correlation
    (lengthscales of tens of um) still carries there. Widening each input by a fraction
    of its physical RBF lengthscale flags what the model has not seen, not every new day.

    Args:
        train_w: (N, 8) training inputs, physical units.
        lengthscale: (8,) physical RBF lengthscales (m, rad); None: no widening.
        margin: lengthscales added on each side (>= 0).
    """
    w = np.asarray(train_w, dtype=np.float64)
    low, high = w.min(0), w.max(0)
    if lengthscale is None or margin == 0:
        return low, high
    if not (math.isfinite(margin) and margin >= 0):
        raise NapasError(f"domain margin must be a finite number >= 0, got {margin!r}")
    pad = float(margin) * np.asarray(lengthscale, dtype=np.float64).reshape(-1)
    if pad.shape != low.shape or not np.all(np.isfinite(pad)):
        raise NapasError(f"domain margin: lengthscale must be {low.shape[0]} finite values")
    return low - pad, high + pad


def output_bound(train_y: np.ndarray, factor: float = CLAMP_FACTOR) -> float:
    """Bound on an exported predictor's ``|output|`` (N): ``factor * max |y_train|``.

    A learned feedforward has no business commanding several times the largest
    disturbance it was trained on. All-zero targets give 1.0 (any positive bound).
    """
    if not (math.isfinite(factor) and factor > 0):
        raise NapasError(f"clamp_factor must be > 0, got {factor}")
    bound = float(factor) * float(np.max(np.abs(np.asarray(train_y, dtype=np.float64))))
    return bound if bound > 0 else 1.0
