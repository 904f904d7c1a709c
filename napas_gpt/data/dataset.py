"""The canonical grid dataset: what a grid experiment on the machine (or the twin) yields.

File format (``.npz``, or a MATLAB ``.mat`` file with the same variable names):

=============  ===========  ==============================================================
name           shape        meaning
=============  ===========  ==============================================================
``w``          N x 8        GP inputs, paper eq. 8 order: x_T^M, y_T^M, x_M^C, y_M^C,
                            z_M^C, chi_M^C, psi_M^C, zeta_M^C (m, m, m, m, m, rad, rad, rad)
``fz``         N            settled total z force command (N)
``fz_ff``      N            z feedforward at that point, gravity compensation m g (N)
``experiment`` N (int)      repetition index of the grid experiment
``meta``       str          JSON: units, source, config, seed (free-form beyond that)
=============  ===========  ==============================================================

The disturbance target is y = fz_ff - fz (paper eq. 5: at steady state the integrator makes
fz = fz_ff - F_dist).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io

from napas_gpt.errors import NapasError, whole_number
from napas_gpt.io import atomic_path

REQUIRED_KEYS = ("w", "fz", "fz_ff", "experiment")
#: The GP input order w (paper eq. 8) and its SI units: the one definition every module uses.
INPUT_NAMES: tuple[str, ...] = (
    "x_T_M",
    "y_T_M",
    "x_M_C",
    "y_M_C",
    "z_M_C",
    "chi_M_C",
    "psi_M_C",
    "zeta_M_C",
)
INPUT_UNITS: tuple[str, ...] = ("m", "m", "m", "m", "m", "rad", "rad", "rad")
NUM_INPUTS = 8
#: |x|, |y| above this (m) means the file is almost surely in mm: no planar stage is 1 m.
MAX_PLAUSIBLE_POSITION_M = 1.0
#: The fewest points a training pool or a validation repetition may have: a BFR needs a
#: target that varies, a GP a few points per input.
MIN_SPLIT_POINTS = 10
#: pose entries above this (m or rad) are not air-mount motion; likely mm / mrad or wrong columns.
MAX_PLAUSIBLE_POSE = 0.05


@dataclass
class GridDataset:
    """A validated grid dataset (all arrays float64 except ``experiment``)."""

    w: np.ndarray
    fz: np.ndarray
    fz_ff: np.ndarray
    experiment: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    source: str = "<memory>"

    def __post_init__(self) -> None:
        validate_arrays(self.w, self.fz, self.fz_ff, self.experiment, where=self.source)
        self.w = np.asarray(self.w, dtype=np.float64)
        self.fz = np.asarray(self.fz, dtype=np.float64)
        self.fz_ff = np.asarray(self.fz_ff, dtype=np.float64)
        self.experiment = np.asarray(self.experiment).astype(np.int64)

    @property
    def y(self) -> np.ndarray:
        """Disturbance target y = fz_ff - fz (N), paper eq. 5."""
        return self.fz_ff - self.fz

    def __len__(self) -> int:
        return len(self.fz)

    @property
    def experiments(self) -> np.ndarray:
        return np.unique(self.experiment)

    def subset(self, mask_or_index: np.ndarray) -> GridDataset:
        return GridDataset(
            self.w[mask_or_index],
            self.fz[mask_or_index],
            self.fz_ff[mask_or_index],
            self.experiment[mask_or_index],
            dict(self.meta),
            self.source,
        )

    def sha256(self) -> str:
        """Content hash of the numeric arrays (what the exported predictors record)."""
        h = hashlib.sha256()
        for a in (self.w, self.fz, self.fz_ff, self.experiment):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()


def validate_arrays(
    w: Any, fz: Any, fz_ff: Any, experiment: Any, *, where: str = "dataset"
) -> None:
    """Check shapes, finiteness and units; raise a one-line :class:`NapasError` otherwise."""
    try:
        w = np.asarray(w, dtype=np.float64)
        fz = np.asarray(fz, dtype=np.float64)
        fz_ff = np.asarray(fz_ff, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise NapasError(f"{where}: arrays are not numeric ({err})") from None
    if w.ndim != 2 or w.shape[1] != NUM_INPUTS:
        raise NapasError(f"{where}: 'w' must have shape (N, 8), got {w.shape}")
    n = w.shape[0]
    if n == 0:
        raise NapasError(f"{where}: dataset is empty (0 rows)")
    for name, a in (("fz", fz), ("fz_ff", fz_ff), ("experiment", np.asarray(experiment))):
        if a.reshape(-1).shape[0] != n or a.ndim > 2:
            raise NapasError(
                f"{where}: '{name}' must have shape ({n},) to match 'w', got {a.shape}"
            )
    for name, a in (("w", w), ("fz", fz), ("fz_ff", fz_ff)):
        bad = ~np.isfinite(a)
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            kind = "NaN" if np.isnan(a).any() else "Inf"
            raise NapasError(
                f"{where}: '{name}' has {kind} values in {len(rows)} row(s), first at row {rows[0]}"
            )
    exp = np.asarray(experiment).reshape(-1)
    if not np.all(np.isfinite(exp.astype(float))) or np.any(
        exp.astype(float) != np.round(exp.astype(float))
    ):
        raise NapasError(f"{where}: 'experiment' must hold integer repetition indices")
    xy_max = float(np.abs(w[:, :2]).max())
    if xy_max > MAX_PLAUSIBLE_POSITION_M:
        raise NapasError(
            f"{where}: 'w' columns x_T_M, y_T_M reach {xy_max:g}; positions must be in metres "
            f"(this looks like mm: divide by 1000)"
        )
    pose_max = float(np.abs(w[:, 2:]).max())
    if pose_max > MAX_PLAUSIBLE_POSE:
        col = int(np.abs(w[:, 2:]).max(axis=0).argmax()) + 2
        raise NapasError(
            f"{where}: 'w' column {col} (coil/metrology pose) reaches {pose_max:g}; pose must be in "
            f"m / rad at air-mount scale (um, urad): check units and column order"
        )
    _, first, counts = np.unique(w, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = int(first[counts > 1].min())
        raise NapasError(
            f"{where}: 'w' has {int((counts > 1).sum())} duplicated input row(s), first at row {dup}; "
            f"identical inputs usually mean a copy/paste or logging error"
        )
    y = fz_ff - fz
    if float(np.std(y)) <= 1e-12 * max(1.0, float(np.abs(y).max())):
        raise NapasError(
            f"{where}: target y = fz_ff - fz is constant ({y[0]:g} N): nothing to learn"
        )


def _read_mat(path: Path) -> dict[str, Any]:
    try:
        raw = scipy.io.loadmat(str(path), squeeze_me=False, chars_as_strings=True)
    except NotImplementedError:
        raise NapasError(
            f"{path}: MATLAB v7.3 (HDF5) files are not supported; save with -v7"
        ) from None
    except Exception as err:
        raise NapasError(f"{path}: cannot read MATLAB file ({err})") from None
    out: dict[str, Any] = {}
    for k, v in raw.items():
        if k.startswith("__"):
            continue
        if isinstance(v, np.ndarray) and v.dtype.kind in "US":
            out[k] = "".join(np.asarray(v).reshape(-1).tolist())
        elif isinstance(v, np.ndarray) and v.ndim == 2 and 1 in v.shape and k != "w":
            out[k] = v.reshape(-1)
        else:
            out[k] = v
    return out


def read_arrays(path: str | Path) -> dict[str, Any]:
    """Read a ``.npz`` or ``.mat`` file into a dict without unpickling anything."""
    path = Path(path)
    if not path.exists():
        raise NapasError(f"{path}: file not found")
    if path.is_dir():
        raise NapasError(f"{path}: is a folder, not a .npz or .mat file")
    suffix = path.suffix.lower()
    if suffix == ".mat":
        return _read_mat(path)
    if suffix != ".npz":
        raise NapasError(f"{path}: unsupported file type '{suffix}' (use .npz or .mat)")
    if not zipfile.is_zipfile(path):
        raise NapasError(f"{path}: not an .npz file (no zip archive: truncated, or another format)")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except ValueError as err:
        raise NapasError(
            f"{path}: file holds pickled objects, refused for safety ({err})"
        ) from None
    except Exception as err:
        raise NapasError(f"{path}: cannot read .npz file ({type(err).__name__}: {err})") from None


def parse_meta(raw: Any, where: str) -> dict[str, Any]:
    if raw is None:
        return {}
    text = raw.item() if isinstance(raw, np.ndarray) and raw.ndim == 0 else raw
    if isinstance(text, np.ndarray):
        text = "".join(map(str, text.reshape(-1).tolist()))
    try:
        meta = json.loads(str(text))
    except json.JSONDecodeError as err:
        raise NapasError(
            f"{where}: 'meta' is not valid JSON ({err.msg} at char {err.pos})"
        ) from None
    if not isinstance(meta, dict):
        raise NapasError(f"{where}: 'meta' must be a JSON object")
    return meta


def read_named(
    path: str | Path, required: Sequence[str], what: str, need: str
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The arrays of ``path`` (:func:`read_arrays`) and its parsed ``meta``.

    Raises:
        NapasError: ``"{path}: missing {what}(s) ... ({need} <required>, meta)"``.
    """
    arrays = read_arrays(path)
    missing = [k for k in required if k not in arrays]
    if missing:
        raise NapasError(
            f"{path}: missing {what}(s) {', '.join(missing)} ({need} {', '.join(required)}, meta)"
        )
    return arrays, parse_meta(arrays.get("meta"), str(path))


def load_dataset(path: str | Path) -> GridDataset:
    """Load and validate a grid dataset from ``.npz`` or ``.mat`` (a lab's own file goes
    through a mapping: :func:`napas_gpt.data.lab.load_dataset`)."""
    arrays, meta = read_named(path, REQUIRED_KEYS, "key", "need")
    return GridDataset(
        w=np.asarray(arrays["w"]),
        fz=np.asarray(arrays["fz"]).reshape(-1),
        fz_ff=np.asarray(arrays["fz_ff"]).reshape(-1),
        experiment=np.asarray(arrays["experiment"]).reshape(-1),
        meta=meta,
        source=str(path),
    )


def write_arrays(path: str | Path, arrays: dict[str, Any]) -> Path:
    """Write named arrays atomically as ``.npz`` or MATLAB ``.mat`` (by suffix)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npz", ".mat"):
        raise NapasError(f"{path}: unsupported file type '{suffix}' (use .npz or .mat)")
    with atomic_path(path) as tmp:
        if suffix == ".mat":
            scipy.io.savemat(str(tmp), arrays)
        else:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
    return path


def save_dataset(ds: GridDataset, path: str | Path) -> Path:
    """Write a dataset atomically as ``.npz`` or ``.mat`` (by suffix)."""
    arrays = {
        "w": ds.w,
        "fz": ds.fz,
        "fz_ff": ds.fz_ff,
        "experiment": ds.experiment,
        "meta": json.dumps(ds.meta),
    }
    return write_arrays(path, arrays)


@dataclass
class Split:
    """Index arrays into a dataset: training and validation (and optional selection)."""

    train: np.ndarray
    val: np.ndarray
    val_experiment: int
    train_experiments: list[int]


#: The paper's training-set size (Section 3.2: five repetitions subsampled to 3600 points).
PAPER_TRAINING_POINTS = 3600


def paper_split(
    ds: GridDataset,
    *,
    n_train: int = PAPER_TRAINING_POINTS,
    val_experiment: int | None = None,
    seed: int = 0,
) -> Split:
    """Paper Section 3.2: train on the other repetitions subsampled to ``n_train`` points,
    validate on one held-out repetition (default: the last)."""
    exps = [int(e) for e in ds.experiments]
    if len(exps) < 2:
        raise NapasError(
            f"{ds.source}: need >= 2 repetitions for a held-out split, found {len(exps)}"
        )
    val_e = exps[-1] if val_experiment is None else int(val_experiment)
    if val_e not in exps:
        raise NapasError(f"data.val_experiment={val_e} is not in the dataset (has {exps})")
    val = np.nonzero(ds.experiment == val_e)[0]
    pool = np.nonzero(ds.experiment != val_e)[0]
    if len(pool) < MIN_SPLIT_POINTS or len(val) < MIN_SPLIT_POINTS:
        raise NapasError(
            f"{ds.source}: too small a split (train pool {len(pool)}, validation repetition "
            f"{val_e}: {len(val)} point(s)); each needs >= {MIN_SPLIT_POINTS} for a fit and a BFR"
        )
    if n_train <= 0:
        raise NapasError(f"data.n_train must be > 0, got {n_train}")
    rng = np.random.default_rng(whole_number(seed, "seed", "data"))
    train = np.sort(rng.choice(pool, size=min(n_train, len(pool)), replace=False))
    return Split(
        train=train,
        val=val,
        val_experiment=val_e,
        train_experiments=[e for e in exps if e != val_e],
    )
