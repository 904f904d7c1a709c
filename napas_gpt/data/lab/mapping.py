"""The mapping from a lab's file to the canonical keys: the ``data/log_mapping`` and
``data/grid_mapping`` config groups.

A mapping names, for each canonical key (``t, ref, q, q_cm, f_fb, f_ff`` of a closed-loop log;
``w, fz, fz_ff, experiment`` of a grid dataset), a :class:`SignalMapping`: where the values
are in the file, which columns, in which unit, in which axis order. The dataclasses here are
the one source of the defaults, and the defaults map our own canonical files (every key under
its own name, SI units, canonical order), so ``conf/data/*_mapping/canonical.yaml`` is the bare
``defaults: [base_..._mapping, _self_]``. A lab's mapping is a YAML file in the same groups
(``conf/data/log_mapping/mylab.yaml``) or anywhere (a path); it may extend another mapping of
its group (``defaults: [mylab, _self_]``: a file next to it, else one in ``conf/data/``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from napas_gpt.data.dataset import INPUT_NAMES
from napas_gpt.errors import NapasError

__all__ = [
    "KEYS",
    "GridMappingConfig",
    "KeySpec",
    "LogMappingConfig",
    "ResolvedMapping",
    "SignalMapping",
    "mapping_names",
    "register_configs",
    "resolve_mapping",
]

KINDS = ("log", "grid")


@dataclass
class SignalMapping:
    """Where one canonical key comes from.

    ``source``: a variable (``q``), a struct path (``zpos.signals.values``, ``rec.Y(3).Data``),
    a Simulink signal label, a dSPACE signal name (the full model path or its last part), or a
    regular expression ``re:<pattern>`` matching exactly one signal; or a list of those, whose
    columns are concatenated (six signals for a pose). null: not in the file (the ``default``).
    ``columns``: the columns to keep, 1-based as in MATLAB, of the (concatenated) source.
    ``unit``: the source's unit(s), converted to SI (``napas_gpt.data.lab.units``): one unit,
    one per column, or one per dimension such as ``[mm, mrad]``; null: SI.
    ``axes``: for pose and wrench vectors and ``w``, the canonical axis of each selected column
    (``[y, x, z, rz, ry, rx]``; a leading ``-`` flips the sign); null: canonical order.
    ``time``: a source for this signal's own time vector when it has none attached (an Array
    logged at a decimated rate next to its own time vector); in the unit of ``t``.
    ``scale``: a factor applied after the unit (a sensor gain, -1 for a flipped axis).
    ``default``: the value an absent optional signal takes, with a warning; null: required.
    """

    source: Any = None
    columns: list[int] | None = None
    unit: Any = None
    axes: list[str] | None = None
    time: str | None = None
    scale: float = 1.0
    default: float | None = None


def _signal(source: str | None, **kw: Any) -> Any:
    return field(default_factory=lambda: SignalMapping(source=source, **kw))


@dataclass
class LogMappingConfig:
    """A closed-loop log (:mod:`napas_gpt.data.log`). ``t.source`` null: the time base is
    the finest time vector among the mapped signals; signals on other time vectors, or at a
    decimated rate, are interpolated onto it with a warning. ``q_cm`` is optional (default 0:
    the coil array and metrology frame at their nominal pose, with a warning).
    ``meta_source``: a variable holding the log's JSON meta (read when present);
    ``meta``: entries merged over it (e.g. ``controller: {bandwidth_hz: 9.5, fs: 2000}``).
    ``sample_rate``: Hz; null: the file's meta, else the time base's median step.
    ``max_gap_samples``: a time step longer than this many sample periods is an error.
    """

    description: str = "canonical closed-loop log: every key under its own name, SI units"
    t: SignalMapping = _signal("t")
    ref: SignalMapping = _signal("ref")
    q: SignalMapping = _signal("q")
    q_cm: SignalMapping = _signal("q_cm", default=0.0)
    f_fb: SignalMapping = _signal("f_fb")
    f_ff: SignalMapping = _signal("f_ff")
    meta_source: str | None = "meta"
    meta: dict[str, Any] = field(default_factory=dict)
    sample_rate: float | None = None
    max_gap_samples: float = 3.0


@dataclass
class GridMappingConfig:
    """A grid dataset (:mod:`napas_gpt.data.dataset`). ``experiment`` is optional (default
    0: one repetition, with a warning; the paper split needs two or more)."""

    description: str = "canonical grid dataset: every key under its own name, SI units"
    w: SignalMapping = _signal("w")
    fz: SignalMapping = _signal("fz")
    fz_ff: SignalMapping = _signal("fz_ff")
    experiment: SignalMapping = _signal("experiment", default=0.0)
    meta_source: str | None = "meta"
    meta: dict[str, Any] = field(default_factory=dict)


SCHEMAS: dict[str, type] = {"log": LogMappingConfig, "grid": GridMappingConfig}


@dataclass(frozen=True)
class KeySpec:
    """A canonical key: its columns' dimensions and axis names (with accepted aliases)."""

    name: str
    dims: tuple[str, ...]
    axes: tuple[str, ...]
    aliases: tuple[tuple[str, str], ...] = ()

    @property
    def width(self) -> int:
        return len(self.dims)

    def axis_index(self, name: str) -> int | None:
        lookup = {a.lower(): i for i, a in enumerate(self.axes)}
        for alias, target in self.aliases:
            lookup.setdefault(alias.lower(), self.axes.index(target))
        return lookup.get(str(name).strip().lower())


_POSE_DIMS = ("length",) * 3 + ("angle",) * 3
_WRENCH_DIMS = ("force",) * 3 + ("torque",) * 3
_AXES = ("x", "y", "z", "rx", "ry", "rz")
_WRENCH_ALIASES = tuple(zip(("fx", "fy", "fz", "tx", "ty", "tz"), _AXES))
_CM_ALIASES = (("chi", "rx"), ("psi", "ry"), ("zeta", "rz"))
_W_ALIASES = (("x", "x_T_M"), ("y", "y_T_M"), ("chi", "chi_M_C"), ("psi", "psi_M_C"))

#: The canonical keys of each kind, in file order.
KEYS: dict[str, tuple[KeySpec, ...]] = {
    "log": (
        KeySpec("t", ("time",), ("t",)),
        KeySpec("ref", _POSE_DIMS, _AXES),
        KeySpec("q", _POSE_DIMS, _AXES),
        KeySpec("q_cm", _POSE_DIMS, _AXES, _CM_ALIASES),
        KeySpec("f_fb", _WRENCH_DIMS, _AXES, _WRENCH_ALIASES),
        KeySpec("f_ff", _WRENCH_DIMS, _AXES, _WRENCH_ALIASES),
    ),
    "grid": (
        KeySpec(
            "w", ("length",) * 5 + ("angle",) * 3, INPUT_NAMES, _W_ALIASES + (("zeta", "zeta_M_C"),)
        ),
        KeySpec("fz", ("force",), ("fz",)),
        KeySpec("fz_ff", ("force",), ("fz_ff",)),
        KeySpec("experiment", ("none",), ("experiment",)),
    ),
}


def register_configs(cs: Any) -> None:
    """Store the two mapping schemas in Hydra's ConfigStore (``data/log_mapping/base_log_mapping``,
    ``data/grid_mapping/base_grid_mapping``), which the YAML files under ``conf/data/`` extend."""
    cs.store(group="data/log_mapping", name="base_log_mapping", node=LogMappingConfig)
    cs.store(group="data/grid_mapping", name="base_grid_mapping", node=GridMappingConfig)


# ---------------------------------------------------------------------------- resolution
@dataclass
class ResolvedMapping:
    """A mapping ready to apply: its ``kind`` (``log`` | ``grid``; None: either, as the
    canonical mapping), ``configs`` (kind -> :class:`LogMappingConfig` /
    :class:`GridMappingConfig`), ``name`` and the YAML ``file`` it came from (None: built in)."""

    name: str
    kind: str | None
    configs: dict[str, Any]
    file: Path | None = None

    def config(self, kind: str) -> Any:
        if kind not in self.configs:
            have = ", ".join(self.configs)
            raise NapasError(f"{self.label}: is a {have} mapping, not a {kind} mapping")
        return self.configs[kind]

    @property
    def label(self) -> str:
        return f"mapping '{self.name}'" + (f" ({self.file})" if self.file else "")


def _conf_dirs(kind: str) -> list[Path]:
    dirs = [Path.cwd() / "conf", Path(__file__).resolve().parents[3] / "conf"]
    out: list[Path] = []
    for d in dirs:
        d = d / "data" / f"{kind}_mapping"
        if d not in out:
            out.append(d)
    return out


def mapping_names(kind: str) -> list[str]:
    """The names of the mapping YAML files of ``kind`` under ``conf/data/<kind>_mapping``."""
    names = {p.stem for d in _conf_dirs(kind) if d.is_dir() for p in d.glob("*.yaml")}
    return sorted(names)


def _find(name: str, kind: str) -> Path | None:
    for d in _conf_dirs(kind):
        p = d / f"{name}.yaml"
        if p.is_file():
            return p
    return None


def _load_yaml(path: Path) -> DictConfig:
    try:
        raw = OmegaConf.load(path)
    except Exception as err:
        raise NapasError(
            f"{path}: not a valid YAML mapping ({type(err).__name__}: {err})"
        ) from None
    if not isinstance(raw, DictConfig):
        raise NapasError(f"{path}: a mapping must be a YAML dictionary")
    return raw


def _defaults(raw: DictConfig, path: Path) -> list[str]:
    entries = raw.get("defaults")
    if entries is None:
        return []
    if not isinstance(entries, ListConfig) or not all(isinstance(e, str) for e in entries):
        raise NapasError(
            f"{path}: 'defaults' must be a list of names, e.g. [base_log_mapping, _self_]"
        )
    return list(entries)


def _file_kind(path: Path, seen: tuple[Path, ...] = ()) -> str | None:
    for entry in _defaults(_load_yaml(path), path):
        for kind in KINDS:
            if entry == f"base_{kind}_mapping":
                return kind
        if entry == "_self_":
            continue
        parent = _parent(path, entry, KINDS)
        if parent is not None and parent not in seen:
            found = _file_kind(parent, (*seen, path))
            if found:
                return found
    return None


def _parent(path: Path, entry: str, kinds: tuple[str, ...]) -> Path | None:
    """The mapping a defaults entry names: next to ``path``, else in the conf groups."""
    here = path.parent / f"{entry}.yaml"
    if here.is_file():
        return here
    for kind in kinds:
        found = _find(entry, kind)
        if found is not None:
            return found
    return None


def _compose(path: Path, kind: str, seen: tuple[Path, ...] = ()) -> DictConfig:
    """The YAML at ``path`` with its defaults list applied (Hydra's order; ``_self_`` last
    when absent), not yet checked against the schema."""
    if path in seen:
        raise NapasError(f"{path}: the defaults list refers back to itself")
    raw = _load_yaml(path)
    entries = _defaults(raw, path)
    body = OmegaConf.create({k: v for k, v in raw.items() if k != "defaults"})
    parts: list[Any] = []
    for entry in entries:
        if entry == "_self_":
            parts.append(body)
        elif entry == f"base_{kind}_mapping":
            continue
        elif entry.startswith("base_") and entry.endswith("_mapping"):
            raise NapasError(f"{path}: extends '{entry}', but it is used as a {kind} mapping")
        else:
            parent = _parent(path, entry, (kind,))
            if parent is None:
                raise NapasError(
                    f"{path}: defaults entry '{entry}' is neither base_{kind}_mapping nor a "
                    f"{kind} mapping next to it or in conf/data/{kind}_mapping"
                )
            parts.append(_compose(parent, kind, (*seen, path)))
    if "_self_" not in entries:
        parts.append(body)
    return OmegaConf.merge(*parts) if parts else OmegaConf.create({})


def _typed(kind: str, values: Any, where: str) -> Any:
    schema = OmegaConf.structured(SCHEMAS[kind])
    try:
        merged = OmegaConf.merge(schema, values)
        return OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or ""
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        keys = ", ".join(f.name for f in dataclasses.fields(SignalMapping))
        raise NapasError(
            f"{where}: bad mapping entry{f' {key!r}' if key else ''}: {first} (a key takes: {keys})"
        ) from None


def resolve_mapping(mapping: Any = None, kind: str | None = None) -> ResolvedMapping:
    """A mapping from a name (``conf/data/<kind>_mapping/<name>.yaml``), a YAML path, a dict
    or DictConfig of entries, a config dataclass, or None (the canonical mapping).

    ``kind`` (``log`` | ``grid``): what the mapping is used for; None: what its file says
    (the canonical mapping and a name defined in both groups stay open to either).
    """
    if isinstance(mapping, ResolvedMapping):
        return mapping
    if mapping is None or (isinstance(mapping, str) and mapping.strip() == ""):
        kinds = [kind] if kind else list(KINDS)
        configs = {k: SCHEMAS[k]() for k in kinds}
        return ResolvedMapping("canonical", kind, configs)
    if isinstance(mapping, (LogMappingConfig, GridMappingConfig)):
        k = "log" if isinstance(mapping, LogMappingConfig) else "grid"
        return ResolvedMapping("<config>", k, {k: mapping})
    if isinstance(mapping, (Mapping, DictConfig)):
        if kind is None:
            raise NapasError("a mapping given as a dictionary needs kind='log' or 'grid'")
        body = OmegaConf.create(dict(mapping) if isinstance(mapping, Mapping) else mapping)
        return ResolvedMapping("<dict>", kind, {kind: _typed(kind, body, "mapping")})
    if not isinstance(mapping, (str, Path)):
        raise NapasError(f"mapping must be a name or a YAML path, got {type(mapping).__name__}")
    text = str(mapping).strip()
    if text.endswith((".yaml", ".yml")) or "/" in text or Path(text).is_file():
        path = Path(text).expanduser()
        if not path.is_file():
            raise NapasError(f"mapping {text}: file not found")
        name = path.stem
        file_kind = _file_kind(path)
        if file_kind is None:
            raise NapasError(
                f"{path}: a mapping's defaults list must name base_log_mapping or "
                f"base_grid_mapping (or another mapping that does)"
            )
        if kind is not None and kind != file_kind:
            raise NapasError(f"{path}: is a {file_kind} mapping, not a {kind} mapping")
        found = {file_kind: path}
    else:
        name = text
        found = {k: p for k in ((kind,) if kind else KINDS) if (p := _find(text, k))}
        if not found and text == "canonical":  # no conf/ next to an installed package
            return resolve_mapping(None, kind)
        if not found:
            other = [k for k in KINDS if k != kind and _find(text, k)] if kind else []
            hint = f"; it is a {other[0]} mapping" if other else ""
            known = ", ".join(
                mapping_names(kind or "log") + (mapping_names("grid") if not kind else [])
            )
            raise NapasError(
                f"mapping '{text}': no conf/data/{kind or '{log,grid}'}_mapping/{text}.yaml{hint} "
                f"(known: {known}; or give a path to a .yaml file)"
            )
    configs = {k: _typed(k, _compose(p, k), str(p)) for k, p in found.items()}
    only = next(iter(found)) if len(found) == 1 else kind
    return ResolvedMapping(name, only, configs, next(iter(found.values())))
