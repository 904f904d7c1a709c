"""A lab's file through a mapping into the canonical log or grid dataset.

:func:`read_log` / :func:`read_grid` return the validated
:class:`~napas_gpt.data.log.ClosedLoopLog` / :class:`~napas_gpt.data.dataset.GridDataset`
and an :class:`ImportReport` (what was read, resampled, defaulted; :meth:`ImportReport.summary`
is what ``scripts/import_data.py`` prints). Everything that changes a signal beyond its unit
and axis order (interpolation onto the time base, a trimmed span, a default for an absent
signal) is a :class:`LabDataWarning` and a line of the report, never silent.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from napas_gpt.data.dataset import GridDataset, parse_meta
from napas_gpt.data.lab.mapping import (
    KEYS,
    KeySpec,
    ResolvedMapping,
    SignalMapping,
    resolve_mapping,
)
from napas_gpt.data.lab.source import SourceFile, open_source
from napas_gpt.data.lab.timebase import (
    Clock,
    check_time,
    interpolate,
    is_uniform,
    median_rate,
    same_time,
    uniform_base,
)
from napas_gpt.data.lab.units import column_factors, to_si, unit_label
from napas_gpt.data.log import ClosedLoopLog
from napas_gpt.errors import NapasError, finite_number, positive_number

__all__ = ["ImportReport", "LabDataWarning", "import_file", "read_grid", "read_log"]


class LabDataWarning(UserWarning):
    """A signal was interpolated, trimmed or defaulted on import."""


@dataclass
class ImportReport:
    """What an import read and did (``provenance()`` goes into the canonical file's meta)."""

    path: Path
    reader: str
    mapping: str
    kind: str
    layouts: list[str] = field(default_factory=list)
    sources: dict[str, str] = field(default_factory=dict)
    resampled: list[str] = field(default_factory=list)
    defaulted: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def warn(self, bucket: list[str], message: str) -> None:
        bucket.append(message)
        warnings.warn(f"{self.path}: {message}", LabDataWarning, stacklevel=4)

    def provenance(self) -> dict[str, Any]:
        return {
            "file": str(self.path),
            "reader": self.reader,
            "layouts": self.layouts,
            "mapping": self.mapping,
            "sources": self.sources,
            "resampled": self.resampled,
            "defaulted": self.defaulted,
            "notes": self.notes,
        }

    def summary(self, obj: ClosedLoopLog | GridDataset) -> str:
        """The import summary: duration and rate (logs), ranges per channel in SI units."""
        layout = f" ({', '.join(self.layouts)})" if self.layouts else ""
        lines = [f"{self.path}: {self.reader}{layout}, {self.mapping}"]
        if isinstance(obj, ClosedLoopLog):
            lines.append(
                f"closed-loop log: {len(obj)} samples, {obj.t[-1] - obj.t[0]:.6g} s at "
                f"{obj.sample_rate:.9g} Hz (t from {obj.t[0]:.6g} to {obj.t[-1]:.6g} s)"
            )
        else:
            lines.append(
                f"grid dataset: {len(obj)} points, {len(obj.experiments)} repetition(s) "
                f"{[int(e) for e in obj.experiments]}"
            )
        lines.append(f"  {'key':<10} {'axis':<9} {'unit':<4} {'min':>13} {'max':>13}  source")
        for spec in KEYS[self.kind]:
            values = np.asarray(getattr(obj, spec.name), dtype=np.float64)
            values = values.reshape(len(values), -1)
            for j, axis in enumerate(spec.axes):
                col = values[:, j]
                finite = col[np.isfinite(col)]
                lo, hi = (finite.min(), finite.max()) if finite.size else (np.nan, np.nan)
                src = self.sources.get(spec.name, "") if j == 0 else ""
                nan = f" ({col.size - finite.size} NaN)" if finite.size < col.size else ""
                lines.append(
                    f"  {spec.name if j == 0 else '':<10} {axis if spec.width > 1 else '':<9} "
                    f"{unit_label(spec.dims[j]):<4} {lo:>13.6g} {hi:>13.6g}  {src}{nan}".rstrip()
                )
        for title, items in (
            ("resampled", self.resampled),
            ("defaulted", self.defaulted),
            ("notes", self.notes),
        ):
            lines.append(f"{title}:{'' if items else ' none'}")
            lines.extend(f"  - {item}" for item in items)
        return "\n".join(lines)


@dataclass
class _Part:
    """One source's columns: ``values`` (T, k) as read, ``time`` its own time (s) or None."""

    source: str
    values: np.ndarray
    time: np.ndarray | None
    layout: str
    name: str = ""
    on_base: bool = False

    @property
    def label(self) -> str:
        """``'source'``, with the signal's own name when the source is a pattern or alias."""
        return repr(self.source) + (
            f" ({self.name})" if self.name and self.name != self.source else ""
        )


#: Each mapped key's parts (None: absent from the file).
_Parts = dict[str, list[_Part] | None]


# ------------------------------------------------------------------------ columns
def _select(values: np.ndarray, columns: list[int] | None, where: str) -> np.ndarray:
    if columns is None:
        return values
    cols = list(columns)
    if any(c < 1 for c in cols):
        raise NapasError(f"{where}: columns are 1-based as in MATLAB, got {cols}")
    if len(set(cols)) != len(cols):
        twice = sorted({c for c in cols if cols.count(c) > 1})
        raise NapasError(f"{where}: columns {cols} name column(s) {twice} more than once")
    if any(c > values.shape[1] for c in cols):
        raise NapasError(
            f"{where}: columns {cols} but the source has {values.shape[1]} column(s) "
            f"(wrong dimensions)"
        )
    return values[:, [c - 1 for c in cols]]


def _arrange(values: np.ndarray, spec: SignalMapping, key: KeySpec, where: str) -> np.ndarray:
    """Select ``columns``, convert ``unit`` x ``scale`` to SI, put ``axes`` in canonical order."""
    values = _select(values, spec.columns, where)
    n = values.shape[1]
    names = ", ".join(key.axes)
    if spec.axes is None:
        if n != key.width:
            raise NapasError(
                f"{where}: has {n} column(s), {key.name} needs {key.width} ({names}) "
                f"(wrong dimensions; select them with columns: [...])"
            )
        order, signs = list(range(n)), [1.0] * n
    else:
        axes = [str(a).strip() for a in spec.axes]
        if len(axes) != n:
            raise NapasError(
                f"{where}: axes {axes} name {len(axes)} column(s), the source has {n} (wrong dimensions)"
            )
        order, signs = [], []
        for a in axes:
            idx = key.axis_index(a.lstrip("+-"))
            if idx is None:
                raise NapasError(f"{where}: unknown axis {a!r} for {key.name} (axes: {names})")
            order.append(idx)
            signs.append(-1.0 if a.startswith("-") else 1.0)
        if sorted(order) != list(range(key.width)):
            missing = [key.axes[i] for i in range(key.width) if i not in order]
            raise NapasError(
                f"{where}: axes {axes} must name each of {names} once (missing {missing})"
            )
    factors = column_factors(spec.unit, [key.dims[i] for i in order], where)
    scale = _scale(spec.scale, where)
    out = np.empty((values.shape[0], key.width))
    for j, (i, sign, factor) in enumerate(zip(order, signs, factors)):
        out[:, i] = to_si(values[:, j], sign * factor * scale)
    return out


def _scale(value: Any, where: str) -> float:
    """A mapping's ``scale``: a finite, non-zero factor."""
    scale = finite_number(value, "scale", where)
    if scale == 0.0:
        raise NapasError(f"{where}: scale must be a finite non-zero factor, got {value!r}")
    return scale


def _sources(spec: SignalMapping, where: str) -> list[str] | None:
    src = spec.source
    if src is None:
        return None
    items = [src] if isinstance(src, str) else list(src)
    if not items or not all(isinstance(s, str) and s.strip() for s in items):
        raise NapasError(f"{where}: source must be a name or a list of names, got {src!r}")
    return [s.strip() for s in items]


def _time_factor(cfg: Any, path: Path) -> float:
    return column_factors(cfg.t.unit, ("time",), f"{path}: t")[0] * _scale(
        cfg.t.scale, f"{path}: t"
    )


def _parts(
    src: SourceFile, key: str, spec: SignalMapping, clock: Clock | None
) -> list[_Part] | None:
    """The parts of ``key``; None when it is absent (no source, or not in the file)."""
    names = _sources(spec, f"{src.path}: {key}")
    if names is None:
        return None
    parts = []
    for name in names:
        where = f"{src.path}: signal '{name}' for {key}"
        sig = src.find(name, where)
        if sig is None:
            if src.unreadable(name) is None and spec.default is not None and len(names) == 1:
                return None
            raise NapasError(_missing(src, name, where))
        values, time = sig.load(where)
        if clock is not None and spec.time is not None:
            time = _own_time(src, spec.time, where, clock)
        elif time is not None and clock is not None:
            time = clock.seconds(time)
        parts.append(_Part(name, values, time, sig.layout, sig.name))
    return parts


def _missing(src: SourceFile, name: str, where: str) -> str:
    """The one-line error for a source that names no signal: present but unreadable (what
    it is), or absent (what the file has)."""
    why = src.unreadable(name)
    if why is not None:
        return f"{where}: {why}"
    return f"{where}: not found (missing signal); the file has: {src.available()}"


def _own_time(src: SourceFile, name: str, where: str, clock: Clock) -> np.ndarray:
    sig = src.find(name, f"{where} (its time '{name}')")
    if sig is None:
        raise NapasError(f"{where}: its time vector '{name}' is not in the file: {src.available()}")
    values, _ = sig.load(f"{where} (its time '{name}')")
    if values.shape[1] != 1:
        raise NapasError(f"{where}: its time '{name}' has {values.shape[1]} columns, needs 1")
    return clock.seconds(values[:, 0])


def _describe(parts: list[_Part], spec: SignalMapping) -> str:
    text = ", ".join(repr(p.source) for p in parts)
    extra = []
    if spec.columns is not None:
        extra.append(f"columns {list(spec.columns)}")
    if spec.unit is not None:
        extra.append(f"unit {spec.unit if isinstance(spec.unit, str) else list(spec.unit)}")
    if spec.axes is not None:
        extra.append(f"axes {list(spec.axes)}")
    if float(spec.scale) != 1.0:
        extra.append(f"scale {spec.scale:g}")
    return text + (f" ({'; '.join(extra)})" if extra else "")


def _file_meta(src: SourceFile, name: str | None) -> dict[str, Any]:
    if not name or name not in src.texts:
        return {}
    return parse_meta(src.texts[name], f"{src.path} (variable '{name}')")


def _meta(src: SourceFile, cfg: Any, report: ImportReport, base: dict[str, Any]) -> dict[str, Any]:
    meta = dict(base)
    meta.update(cfg.meta or {})
    meta.setdefault("source", f"imported from {src.path.name}")
    meta["import"] = report.provenance()
    return meta


def _default(
    report: ImportReport, key: str, spec: SignalMapping, shape: tuple[int, int]
) -> np.ndarray:
    """``key``'s default as a ``shape`` array when the file lacks it (a warning and the
    report's source); a NapasError when the mapping gives no default."""
    why = (
        "no source in the mapping" if spec.source is None else f"'{spec.source}' is not in the file"
    )
    if spec.default is None:
        raise NapasError(
            f"{report.path}: {key}: {why} and it has no default (missing signal; map it with "
            f"{key}.source)"
        )
    finite_number(spec.default, "default", f"{report.path}: {key}")
    report.warn(
        report.defaulted,
        f"{key}: {why}; filled with its default {spec.default:g} ({key}.default)",
    )
    report.sources[key] = f"default {spec.default:g}"
    return np.full(shape, float(spec.default))


def _mapped(
    report: ImportReport, key: KeySpec, spec: SignalMapping, parts: list[_Part], values: np.ndarray
) -> np.ndarray:
    """``key`` from its parts' ``values`` side by side (:func:`_arrange`); the report
    records its source and layouts."""
    where = f"{report.path}: signal {', '.join(repr(p.source) for p in parts)} for {key.name}"
    values = _arrange(values, spec, key, where)
    report.sources[key.name] = _describe(parts, spec)
    report.layouts = sorted(set(report.layouts) | {p.layout for p in parts})
    return values


# ------------------------------------------------------------------------ logs
def _time_base(src: SourceFile, cfg: Any, parts: _Parts, clock: Clock) -> tuple[np.ndarray, str]:
    if cfg.t.source is not None:
        names = _sources(cfg.t, f"{src.path}: t")
        assert names is not None
        if len(names) != 1:
            raise NapasError(f"{src.path}: t: source must be one time vector, got {names}")
        where = f"{src.path}: signal '{names[0]}' for t"
        sig = src.find(names[0], where)
        if sig is None:
            raise NapasError(_missing(src, names[0], where))
        values, time = sig.load(where)
        if time is not None and cfg.t.columns is None:
            return clock.seconds(time), f"'{names[0]}' (its time vector)"
        values = _select(values, cfg.t.columns, where)
        if values.shape[1] != 1:
            raise NapasError(
                f"{where}: a time vector has 1 column, this has {values.shape[1]} "
                f"(wrong dimensions; pick one with t.columns)"
            )
        return clock.seconds(values[:, 0]), f"'{names[0]}'"
    timed = [p for ps in parts.values() if ps for p in ps if p.time is not None]
    if not timed:
        raise NapasError(
            f"{src.path}: no time base: no mapped signal carries a time vector; name one with "
            f"t.source (e.g. t.source: tout)"
        )
    best = max(timed, key=lambda p: (median_rate(p.time) if len(p.time) > 1 else 0, len(p.time)))
    return best.time, f"the time vector of '{best.source}'"


def _put_on_time_base(
    report: ImportReport, parts: _Parts, base_raw: np.ndarray, base_name: str, max_gap: float
) -> None:
    """Check each part's own time vector; a part without one must have the time base's
    length (one stored transposed is turned) and takes the base as its time."""
    n_raw = len(base_raw)
    for key, ps in parts.items():
        for p in ps or []:
            where = f"{report.path}: signal '{p.source}' for {key}"
            if p.time is not None:
                check_time(p.time, f"{where} (its time)", max_gap)
                continue
            if p.values.shape[0] != n_raw and p.values.shape[1] == n_raw:
                p.values = p.values.T
                report.notes.append(
                    f"{key}: '{p.source}' was stored transposed (columns x samples)"
                )
            if p.values.shape[0] != n_raw:
                raise NapasError(
                    f"{where}: has {p.values.shape[0]} samples but the time base {base_name} has "
                    f"{n_raw} (wrong dimensions; give it its own time vector with {key}.time)"
                )
            p.time, p.on_base = base_raw, True


def _common_base(
    report: ImportReport, parts: _Parts, base_raw: np.ndarray, base_name: str, fs: float
) -> tuple[np.ndarray, np.ndarray]:
    """The uniform ``fs`` time base [s] over the span every signal covers and the mask of
    the raw base's samples in it; trimming or a non-uniform raw base is warned."""
    timed = [p for ps in parts.values() for p in ps or []]
    lo = max([base_raw[0]] + [p.time[0] for p in timed])
    hi = min([base_raw[-1]] + [p.time[-1] for p in timed])
    tol = 1e-6 / fs
    if hi - lo < 1.0 / fs:
        raise NapasError(
            f"{report.path}: the mapped signals' time vectors do not overlap ({lo:g} to {hi:g} s)"
        )
    keep = (base_raw >= lo - tol) & (base_raw <= hi + tol)
    if is_uniform(base_raw, fs):
        base = base_raw[keep]
    else:
        base = uniform_base(float(base_raw[keep][0]), float(base_raw[keep][-1]), fs)
        steps = np.diff(base_raw)
        report.warn(
            report.resampled,
            f"t: {base_name} is not uniformly sampled at {fs:.9g} Hz (steps {steps.min():.6g} to "
            f"{steps.max():.6g} s); every signal interpolated onto a uniform {fs:.9g} Hz base",
        )
    dropped = int(len(base_raw) - keep.sum())
    if dropped:
        report.warn(
            report.notes,
            f"t: trimmed to the span every signal covers ({lo:.6g} to {hi:.6g} s): "
            f"{int((base_raw < lo - tol).sum())} sample(s) dropped at the start, "
            f"{int((base_raw > hi + tol).sum())} at the end",
        )
    return base, keep


def _columns_on_base(
    report: ImportReport,
    key: str,
    parts: list[_Part],
    base: np.ndarray,
    base_raw: np.ndarray,
    keep: np.ndarray,
    fs: float,
) -> list[np.ndarray]:
    """Each part's values on ``base``: as they are, trimmed to ``keep``, or linearly
    interpolated (warned for parts on their own time vector)."""
    columns, moved = [], []
    for p in parts:
        if same_time(p.time, base, fs):
            columns.append(p.values)
        elif is_uniform(base_raw, fs) and same_time(p.time, base_raw, fs):
            columns.append(p.values[keep])
        else:
            columns.append(interpolate(p.values, p.time, base))
            if not p.on_base and not same_time(p.time, base_raw, fs):  # else: warned above
                moved.append(p)
    if moved:
        rates = sorted({(len(p.time), median_rate(p.time)) for p in moved})
        grids = "; ".join(f"{n} samples, {r:.9g} Hz" for n, r in rates)
        report.warn(
            report.resampled,
            f"{key}: {', '.join(p.label for p in moved)} on its own time vector ({grids}); "
            f"linearly interpolated onto the {fs:.9g} Hz base",
        )
    return columns


def _read_log(src: SourceFile, cfg: Any, report: ImportReport) -> ClosedLoopLog:
    path = src.path
    max_gap = finite_number(cfg.max_gap_samples, "max_gap_samples", str(path))
    if max_gap < 1.0:
        raise NapasError(
            f"{path}: max_gap_samples must be >= 1 (sample periods), got {cfg.max_gap_samples}"
        )
    clock = Clock(_time_factor(cfg, path))
    keys = KEYS["log"][1:]
    parts = {k.name: _parts(src, k.name, getattr(cfg, k.name), clock) for k in keys}
    base_raw, base_name = _time_base(src, cfg, parts, clock)
    if clock.origin_s:
        report.notes.append(
            f"t: clock time stamps, counted from the first one ({clock.origin_s:.15g} s, "
            "meta.time_origin_s)"
        )
    report.sources["t"] = base_name
    check_time(base_raw, f"{path}: time base {base_name}", max_gap)
    _put_on_time_base(report, parts, base_raw, base_name, max_gap)
    file_meta = _file_meta(src, cfg.meta_source)
    rate = cfg.sample_rate if cfg.sample_rate is not None else file_meta.get("sample_rate")
    fs = median_rate(base_raw) if rate is None else positive_number(rate, "sample_rate", str(path))
    base, keep = _common_base(report, parts, base_raw, base_name, fs)
    arrays: dict[str, np.ndarray] = {}
    for key in keys:
        spec, ps = getattr(cfg, key.name), parts[key.name]
        if ps is None:
            arrays[key.name] = _default(report, key.name, spec, (len(base), key.width))
        else:
            columns = _columns_on_base(report, key.name, ps, base, base_raw, keep, fs)
            arrays[key.name] = _mapped(report, key, spec, ps, np.concatenate(columns, axis=1))
    base_meta = dict(file_meta)
    base_meta["sample_rate"] = fs
    base_meta.setdefault("units", {"t": "s", "pose": "m, rad", "wrench": "N, N m"})
    meta = _meta(src, cfg, report, base_meta)
    meta["sample_rate"] = fs
    if clock.origin_s:
        meta["time_origin_s"] = clock.origin_s
    return ClosedLoopLog(t=base, meta=meta, source=str(path), **arrays)


# ------------------------------------------------------------------------ grids
def _read_grid(src: SourceFile, cfg: Any, report: ImportReport) -> GridDataset:
    path = src.path
    specs = {k.name: k for k in KEYS["grid"]}
    parts = {k: _parts(src, k, getattr(cfg, k), None) for k in specs}
    ref_key = next((k for k in ("fz", "fz_ff", "w") if parts[k]), None)
    if ref_key is None:
        raise NapasError(
            f"{path}: a grid dataset needs fz, fz_ff or w from the file (missing signal; "
            f"map them with fz.source, fz_ff.source, w.source)"
        )
    n = parts[ref_key][0].values.shape[0]  # type: ignore[index]
    arrays: dict[str, np.ndarray] = {}
    for key, spec_key in specs.items():
        spec, ps = getattr(cfg, key), parts[key]
        if ps is None:
            arrays[key] = _default(report, key, spec, (n, spec_key.width))
            continue
        for p in ps:
            if p.values.shape[0] != n and p.values.shape[1] == n:
                p.values = p.values.T
                report.notes.append(f"{key}: '{p.source}' was stored transposed (columns x rows)")
            if p.values.shape[0] != n:
                raise NapasError(
                    f"{path}: signal '{p.source}' for {key} has {p.values.shape[0]} rows but "
                    f"'{parts[ref_key][0].source}' for {ref_key} has {n} (wrong dimensions)"  # type: ignore[index]
                )
        arrays[key] = _mapped(
            report, spec_key, spec, ps, np.concatenate([p.values for p in ps], axis=1)
        )
    meta = _meta(src, cfg, report, _file_meta(src, cfg.meta_source))
    return GridDataset(
        w=arrays["w"],
        fz=arrays["fz"][:, 0],
        fz_ff=arrays["fz_ff"][:, 0],
        experiment=arrays["experiment"][:, 0],
        meta=meta,
        source=str(path),
    )


# ------------------------------------------------------------------------ entry points
def _detect_kind(src: SourceFile) -> str:
    if "w" in src.signals and "fz" in src.signals:
        return "grid"
    if "t" in src.signals and "q" in src.signals:
        return "log"
    raise NapasError(
        f"{src.path}: cannot tell a log from a grid dataset with the canonical mapping; "
        f"give kind=log or kind=grid, or a mapping (the file has: {src.available()})"
    )


def import_file(
    path: str | Path, mapping: Any = None, kind: str | None = None
) -> tuple[ClosedLoopLog | GridDataset, ImportReport]:
    """Read ``path`` through ``mapping`` (a name, a YAML path, a dict, None: canonical) into
    a log or a grid dataset: ``kind``, else the mapping's kind, else what the file holds."""
    if kind not in (None, "log", "grid"):
        raise NapasError(f"kind must be log or grid, got {kind!r}")
    resolved: ResolvedMapping = resolve_mapping(mapping, kind)
    with open_source(path) as src:
        kind = kind or resolved.kind or _detect_kind(src)
        cfg = resolved.config(kind)
        report = ImportReport(Path(path), src.reader, resolved.label, kind)
        if kind == "log":
            return _read_log(src, cfg, report), report
        return _read_grid(src, cfg, report), report


def read_log(path: str | Path, mapping: Any = None) -> tuple[ClosedLoopLog, ImportReport]:
    """A closed-loop log from a lab's file through ``mapping`` (``data/log_mapping``)."""
    log, report = import_file(path, mapping, "log")
    assert isinstance(log, ClosedLoopLog)
    return log, report


def read_grid(path: str | Path, mapping: Any = None) -> tuple[GridDataset, ImportReport]:
    """A grid dataset from a lab's file through ``mapping`` (``data/grid_mapping``)."""
    ds, report = import_file(path, mapping, "grid")
    assert isinstance(ds, GridDataset)
    return ds, report
