"""The candidate library: the built-in candidates and their construction from a config.

The candidates themselves are in :mod:`napas_gpt.gap.static_candidates` (z force of the
pose) and :mod:`napas_gpt.gap.loop_candidates` (forces of the motion and commands, the
sensor error); the interface in :mod:`napas_gpt.gap.terms`. They are re-exported here, so
``_target_: napas_gpt.gap.candidates.<Class>`` names any of them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from hydra.utils import get_class
from omegaconf import DictConfig, OmegaConf

from napas_gpt.errors import NapasError
from napas_gpt.gap.generic_candidates import GENERIC, default_generic
from napas_gpt.gap.loop_candidates import (
    ActuatorDelay,
    EddyDamping,
    ForceCrosstalk,
    GainError,
    SensorPeriodicError,
)
from napas_gpt.gap.static_candidates import FrameCoupling, MagnetPitchRipple, TiltTrend
from napas_gpt.gap.terms import Candidate

__all__ = [
    "BUILTIN",
    "ActuatorDelay",
    "Candidate",
    "EddyDamping",
    "ForceCrosstalk",
    "FrameCoupling",
    "GainError",
    "MagnetPitchRipple",
    "SensorPeriodicError",
    "TiltTrend",
    "build_candidates",
    "build_generic",
    "default_candidates",
]

#: The built-in library, in report order.
BUILTIN: dict[str, type[Candidate]] = {
    cls.name: cls
    for cls in (
        MagnetPitchRipple,
        FrameCoupling,
        TiltTrend,
        EddyDamping,
        ForceCrosstalk,
        ActuatorDelay,
        GainError,
        SensorPeriodicError,
    )
}


def default_candidates() -> list[Candidate]:
    """The built-in library with default settings."""
    return [cls() for cls in BUILTIN.values()]


def _build_one(
    name: str, spec: dict[str, Any], builtin: Mapping[str, type[Candidate]], group: str
) -> Candidate:
    """One candidate from its config entry (``_target_`` popped here)."""
    target = spec.pop("_target_", None)
    try:
        if target is None:
            if name not in builtin:
                raise NapasError(
                    f"gap.{group}.{name}: no _target_ and not a built-in ({', '.join(builtin)})"
                )
            cand = builtin[name](**spec)
        else:
            cls = get_class(str(target))
            if not (isinstance(cls, type) and issubclass(cls, Candidate)):
                raise NapasError(
                    f"gap.{group}.{name}: _target_ {target} is not a "
                    "napas_gpt.gap.candidates.Candidate subclass"
                )
            cand = cls(**spec)
    except NapasError:
        raise
    except TypeError as err:
        raise NapasError(f"gap.{group}.{name}: bad parameters: {err}") from None
    except Exception as err:  # import errors from hydra come wrapped in long chains
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise NapasError(f"gap.{group}.{name}: cannot build {target}: {msg}") from None
    if cand.name != name and target is not None and type(cand).name == cand.name:
        # A user's class listed under its own key: the key names it in the report.
        cand.name = name  # type: ignore[misc]
    return cand


def _build_group(
    cfg: Mapping[str, Any] | DictConfig,
    builtin: Mapping[str, type[Candidate]],
    group: str,
    allow_empty: bool,
) -> list[Candidate]:
    items = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    out: list[Candidate] = []
    for name, spec in dict(items).items():
        if spec is None:
            continue
        if not isinstance(spec, Mapping):
            raise NapasError(f"gap.{group}.{name}: expected a mapping, got {spec!r}")
        spec = dict(spec)
        if not spec.get("enabled", True):
            continue
        out.append(_build_one(str(name), spec, builtin, group))
    names = [c.name for c in out]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise NapasError(f"gap.{group}: duplicate names {dupes}")
    if not out and not allow_empty:
        raise NapasError(f"gap.{group}: no candidate enabled")
    return out


def build_candidates(cfg: Mapping[str, Any] | None) -> list[Candidate]:
    """Candidates from the ``gap.candidates`` config: ``name -> {_target_, enabled, ...}``.

    ``_target_`` names any :class:`Candidate` subclass (a user's own included); an entry
    without ``_target_`` must be a built-in name. ``null`` or ``enabled: false`` drops it.
    """
    if cfg is None:
        return default_candidates()
    return _build_group(cfg, BUILTIN, "candidates", allow_empty=False)


def build_generic(cfg: Mapping[str, Any] | None) -> list[Candidate]:
    """The generic terms from the ``gap.generic`` config (same layout as ``candidates``;
    an empty mapping switches them off)."""
    if cfg is None:
        return list(default_generic())
    return _build_group(cfg, GENERIC, "generic", allow_empty=True)
