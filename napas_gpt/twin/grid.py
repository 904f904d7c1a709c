"""Grid experiments on the twin (paper Section 3.1): settle at each x-y grid point, record.

At each grid point the stage settles; the integral action then makes the z force command
equal to the feedforward minus the static disturbance (paper eq. 5), which is recorded
with measurement noise, together with the estimated coil/metrology pose.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from napas_gpt.data.dataset import INPUT_NAMES, GridDataset

# Re-exported for callers that still import it from here (tests/twin); its home is data.
from napas_gpt.errors import NapasError, whole_number
from napas_gpt.twin.plant import Twin

#: A grid of more points (all repetitions) is refused: at 1e7 the arrays alone are ~1 GB,
#: and a mistyped step (1e-9 m) would run out of memory.
MAX_GRID_POINTS = 10_000_000


@dataclass(frozen=True)
class GridSpec:
    """The paper's grid: x, y in [0.01, 0.1] m, 2 mm step, 6 repetitions.

    ``dwell`` (s) is the time spent per point (settling + averaging); it sets how far the
    air mounts drift within one repetition. ``serpentine`` scans rows back and forth.
    """

    x_min: float = 0.01
    x_max: float = 0.1
    y_min: float = 0.01
    y_max: float = 0.1
    step: float = 0.002
    repetitions: int = 6
    dwell: float = 1.5
    serpentine: bool = True

    def _count(self, lo: float, hi: float, axis: str) -> int:
        """Points on one axis: as many steps as fit in [lo, hi] (a last point never past
        ``hi``), the quotient floored with a 1e-9 slack so 0.01..0.1 at 2 mm gives 46
        points despite float drift."""
        steps = (hi - lo) / self.step
        if steps < 1.0 - 1e-9:
            raise NapasError(
                f"grid.step {self.step} m is larger than the {axis} span {hi - lo:.6g} m: "
                "the grid would be one point per row"
            )
        return int(math.floor(min(steps, 1e12) + 1e-9)) + 1

    def points(self) -> np.ndarray:
        """Grid points (P x 2) in scan order."""
        if not self.step > 0:
            raise NapasError(f"grid.step must be > 0 m, got {self.step}")
        if not (self.x_max > self.x_min and self.y_max > self.y_min):
            raise NapasError("grid: need x_max > x_min and y_max > y_min")
        if self.repetitions < 1:
            raise NapasError(f"grid.repetitions must be >= 1, got {self.repetitions}")
        if not self.dwell >= 0:
            raise NapasError(f"grid.dwell must be >= 0 s, got {self.dwell}")
        nx, ny = (
            self._count(lo, hi, a)
            for lo, hi, a in ((self.x_min, self.x_max, "x"), (self.y_min, self.y_max, "y"))
        )
        if nx * ny * self.repetitions > MAX_GRID_POINTS:
            raise NapasError(
                f"grid: {nx} x {ny} points x {self.repetitions} repetitions at step "
                f"{self.step} m is over {MAX_GRID_POINTS:.0e} points: is the step in m?"
            )
        xs = self.x_min + self.step * np.arange(nx)
        ys = self.y_min + self.step * np.arange(ny)
        rows = []
        for j, y in enumerate(ys):
            xr = xs[::-1] if (self.serpentine and j % 2) else xs
            rows.append(np.column_stack([xr, np.full(nx, y)]))
        return np.vstack(rows)


def grid_experiment(
    twin: Twin, grid: GridSpec, *, seed: int = 0, offsets: np.ndarray | None = None
) -> GridDataset:
    """Run ``grid.repetitions`` grid experiments on the twin; return the canonical dataset.

    ``offsets`` (repetitions x 6) fixes the per-repetition air-mount offsets (tests use it);
    by default they are drawn from the twin's drift model.
    """
    rng = np.random.default_rng(whole_number(seed, "seed", "grid experiment"))
    xy = grid.points()
    p = len(xy)
    t = grid.dwell * np.arange(p)
    w_all, fz_all, ffz_all, exp_all = [], [], [], []
    fz_ff = twin.mass * twin.gravity
    for r in range(grid.repetitions):
        off = None if offsets is None else np.asarray(offsets[r], dtype=float)
        q_true = twin.drift.sample(t, rng, offset=off)
        w_true = np.column_stack([xy, q_true])
        dist = twin.static_disturbance(w_true).numpy()
        # What the machine records: estimated pose, measured position, noisy settled force.
        w_meas = w_true.copy()
        w_meas[:, :2] += twin.sensors.position_noise * rng.standard_normal((p, 2))
        w_meas[:, 2:] += np.asarray(twin.sensors.pose_noise) * rng.standard_normal((p, 6))
        fz = fz_ff - dist + twin.sensors.force_noise * rng.standard_normal(p)
        w_all.append(w_meas)
        fz_all.append(fz)
        ffz_all.append(np.full(p, fz_ff))
        exp_all.append(np.full(p, r))
    meta = {
        "source": "napas_gpt twin grid experiment",
        "units": {"w": "m, m, m, m, m, rad, rad, rad", "fz": "N", "fz_ff": "N"},
        "input_names": list(INPUT_NAMES),
        "seed": seed,
        "grid": grid.__dict__,
        "mass": twin.mass,
        "gravity": twin.gravity,
        # Ground truth, for the report's noise ceiling only; analysis tools never read it.
        "twin_ground_truth": {
            "effects": twin.ground_truth(),
            "force_noise": twin.sensors.force_noise,
        },
    }
    json.dumps(meta)  # fail here, not at save time, if a custom effect has odd parameters
    return GridDataset(
        w=np.vstack(w_all),
        fz=np.concatenate(fz_all),
        fz_ff=np.concatenate(ffz_all),
        experiment=np.concatenate(exp_all),
        meta=meta,
        source="twin",
    )
