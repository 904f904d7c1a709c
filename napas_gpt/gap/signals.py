"""What the gap reads from a log: :class:`Signals`, and valid-sample segments.

Candidates, the localization and the re-simulation read a log only through
:class:`Signals`: the reference and its derivatives, the measured pose, the
coil/metrology pose ``q_cm`` and the commanded wrench ``f_cmd = f_fb + f_ff``. Static terms
use the *measured* in-plane position (nanometre noise), in the coil frame
(:func:`napas_gpt.data.geometry.translator_in_coil_frame`): it is where the stage was, and
with the reference instead the map's gradient times the tracking error (700 N/m x um for
the ripple) would look like a gap.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.signal

from napas_gpt.arrays import FloatArray
from napas_gpt.data.log import ClosedLoopLog

__all__ = [
    "POSE_LOWPASS_HZ",
    "VELOCITY_LOWPASS_HZ",
    "Signals",
    "hold_nan",
    "signals_from_log",
    "zero_phase_lowpass",
]

#: Default low-pass of the logged coil/metrology pose [Hz] (see :func:`signals_from_log`).
POSE_LOWPASS_HZ = 10.0
#: Low-pass of the measured pose before its velocity is taken [Hz]: the tracking-error
#: motion lies below the ~10 Hz loop bandwidth, while the differentiated sensor noise
#: grows with frequency -- and that noise is in the gap itself (a z damping fitted on it
#: would find spurious "damping").
VELOCITY_LOWPASS_HZ = 30.0
#: Highest low-pass corner as a fraction of the sample rate (below Nyquist, stable design).
_MAX_CORNER = 0.45


@dataclass
class Signals:
    """Per-sample signals of one log, as candidates see them (SI units, T samples).

    Attributes:
        t: time (T,) [s]; fs: sample rate [Hz].
        ref, ref_vel, ref_acc, ref_jerk: reference pose and its first three derivatives
            (T x 6) [m, m/s, m/s^2, m/s^3 / rad ...], central differences of ``ref``.
        q: measured pose (T x 6); q_cm: coil/metrology pose x, y, z, chi, psi, zeta (T x 6),
            low-passed (:func:`signals_from_log`), for the candidates' regressors;
            q_cm_raw: as logged, for the sim's static model (:attr:`w`).
        vel: velocity of the measured pose (T x 6), zero-phase low-passed at
            :data:`VELOCITY_LOWPASS_HZ` before the central difference (the sensor noise
            would dominate it otherwise); it includes the tracking-error motion the
            reference lacks.
        f_cmd: commanded wrench f_fb + f_ff (T x 6) [N, N m].
        masses: per-axis mass / inertia (6,) [kg, kg m^2].
        source: where the signals came from (for messages).
    """

    t: FloatArray
    fs: float
    ref: FloatArray
    ref_vel: FloatArray
    ref_acc: FloatArray
    ref_jerk: FloatArray
    q: FloatArray
    q_cm: FloatArray
    f_cmd: FloatArray
    masses: FloatArray
    source: str = "<memory>"
    vel: FloatArray | None = None
    q_cm_raw: FloatArray | None = None

    @property
    def ts(self) -> float:
        return 1.0 / self.fs

    def __len__(self) -> int:
        return len(self.t)

    @property
    def xy(self) -> FloatArray:
        """Measured in-plane position (T x 2) [m]: where the stage actually was."""
        return self.q[:, :2]

    @property
    def velocity(self) -> FloatArray:
        """Velocity of the measured pose (:attr:`vel`), else of the reference (T x 6)."""
        return self.vel if self.vel is not None else self.ref_vel

    @property
    def w(self) -> FloatArray:
        """GP input (T x 8): measured x, y and the logged coil/metrology pose (eq. 8).

        The pose as logged (not low-passed): it is what the sim's learned model sees; its
        estimation noise then enters the gap as white force, which the noise floor models
        (a low-passed pose would make it coloured, below the floor's band).
        """
        pose = self.q_cm if self.q_cm_raw is None else self.q_cm_raw
        return np.concatenate([self.xy, pose], axis=1)


def hold_nan(a: FloatArray) -> FloatArray:
    """Forward-fill non-finite rows (then back-fill the head) so filters can run.

    Only for computing derivatives and sim inputs; every affected sample is excluded from
    statistics and fits by the validity mask, so nothing is interpolated into results.
    """
    out = np.array(a, dtype=np.float64, copy=True)
    bad = ~np.isfinite(out)
    if not bad.any():
        return out
    for j in range(out.shape[1]):
        col = out[:, j]
        ok = np.isfinite(col)
        if not ok.any():
            col[:] = 0.0
            continue
        idx = np.where(ok, np.arange(len(col)), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.argmax(ok))
        idx[:first] = first
        out[:, j] = col[idx]
    return out


def zero_phase_lowpass(x: FloatArray, cutoff_hz: float, fs: float, order: int) -> FloatArray:
    """Zero-phase Butterworth low-pass along axis 0 (even padding), corner <= 0.45 fs."""
    sos = scipy.signal.butter(order, min(float(cutoff_hz), _MAX_CORNER * fs), fs=fs, output="sos")
    return np.ascontiguousarray(scipy.signal.sosfiltfilt(sos, x, axis=0, padtype="even"))


def signals_from_log(
    log: ClosedLoopLog, masses: Sequence[float], pose_lowpass_hz: float | None = POSE_LOWPASS_HZ
) -> Signals:
    """:class:`Signals` of a log; derivatives of the reference by central differences.

    The coil/metrology pose of the candidates' regressors is low-passed (zero phase, 2nd
    order, ``pose_lowpass_hz``; None or 0: raw): the frame moves on its air mounts at a few
    Hz at most, while its estimate carries white noise, which in a regressor would bias
    pose couplings low (errors in variables) and let a pose coupling "explain" the white
    force the noise injects through the sim's static model (1e5 N/m on the airgap: ~0.01 N),
    which belongs to the noise floor.
    """
    fs = log.sample_rate
    ts = 1.0 / fs
    ref = hold_nan(log.ref)
    vel = np.gradient(ref, ts, axis=0)
    acc = np.gradient(vel, ts, axis=0)
    jerk = np.gradient(acc, ts, axis=0)
    q = hold_nan(log.q)
    # sosfiltfilt needs more samples than its padding (27 for 4th order, 15 for 2nd).
    q_smooth = zero_phase_lowpass(q, VELOCITY_LOWPASS_HZ, fs, 4) if len(q) > 27 else q
    q_cm_raw = hold_nan(log.q_cm)
    q_cm = q_cm_raw
    if pose_lowpass_hz and len(q_cm) > 15:
        q_cm = zero_phase_lowpass(q_cm, float(pose_lowpass_hz), fs, 2)
    return Signals(
        t=log.t,
        fs=fs,
        ref=ref,
        ref_vel=vel,
        ref_acc=acc,
        ref_jerk=jerk,
        vel=np.gradient(q_smooth, ts, axis=0),
        q=q,
        q_cm=q_cm,
        q_cm_raw=q_cm_raw,
        f_cmd=hold_nan(log.f_fb + log.f_ff),
        masses=np.asarray(masses, dtype=np.float64),
        source=log.source,
    )
