"""The ``gap`` config: one structured source of every default of the diagnosis.

:class:`GapConfig` (with its sections) is what ``conf/gap/default.yaml`` extends (it is
stored in Hydra's ConfigStore as ``gap/base_gap`` by :func:`register_configs`), what
:func:`gap_config` overlays a user's mapping on, and what :func:`napas_gpt.gap.diagnose`
reads. Units are SI (Hz, s, m, kg) unless a field says otherwise.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

from napas_gpt.constants import GRAVITY
from napas_gpt.errors import NapasError
from napas_gpt.gap.candidates import BUILTIN
from napas_gpt.gap.generic_candidates import GENERIC
from napas_gpt.gap.signals import POSE_LOWPASS_HZ

__all__ = [
    "AttributionSection",
    "BootstrapSection",
    "ControllerSection",
    "GapConfig",
    "LocalizeSection",
    "NoiseSection",
    "SignificanceSection",
    "SimSection",
    "SplitSection",
    "gap_config",
    "merged_config",
    "register_configs",
    "section",
]

Section = TypeVar("Section")


@dataclass
class ControllerSection:
    """The sim's feedback controller (:func:`napas_gpt.sim.control.design_controller`).

    ``bandwidth_hz`` [Hz] and the design rules (``integrator_ratio``, ``lead_ratio``,
    ``lowpass_ratio``, ``lowpass_damping``, dimensionless); None takes the design's own
    default (the paper's validation controller), so it has one home. It is the sim's
    hypothesis only: a log's own controller (``meta.controller`` coefficients or settings,
    else identified from the log) takes precedence, see ``SimSection.controller_mismatch``.
    """

    bandwidth_hz: float | None = None
    integrator_ratio: float | None = None
    lead_ratio: float | None = None
    lowpass_ratio: float | None = None
    lowpass_damping: float | None = None


@dataclass
class SimSection:
    """The nominal model the logs are re-simulated with (:mod:`napas_gpt.gap.sim_model`).

    Attributes:
        fs: the sim's control rate [Hz]; None (default) follows the log's own rate; a set
            rate the log does not have is an error.
        masses: (x, y, z, rx, ry, rz) [kg, kg m^2]; None = :data:`napas_gpt.constants.NAPAS_MASSES`.
        gravity: [m/s^2].
        controller: the sim's feedback controller design.
        controller_mismatch: a log made with another controller: ``use_log`` (default:
            re-simulate with the log's controller -- its ``meta.controller`` coefficients
            ``sos`` / ``tf`` / ``ss`` as given, its design settings rebuilt, or, without
            ``meta.controller``, the one identified from its error -> f_fb) or ``error``
            (refuse it).
        identify_order: ARX order ``n`` (``n`` poles, ``n + 1`` numerator coefficients) of
            a controller identified from a log without ``meta.controller``; None: the
            smallest order 1..12 that fits the held-out tail of the log
            (:mod:`napas_gpt.gap.controller_id`).
        identify_min_vaf: the least held-out fit (variance accounted for) [%] an identified
            controller needs; below it the log is refused (one-line error with the fit).
        predictor: exported GP predictor file: the learned static model as a plant term.
        pose_lowpass_hz: zero-phase low-pass of the logged coil/metrology pose [Hz] (its
            estimate is noisy); None or 0: raw.
    """

    fs: float | None = None
    masses: list[float] | None = None
    gravity: float = GRAVITY
    controller: ControllerSection = field(default_factory=ControllerSection)
    controller_mismatch: str = "use_log"
    identify_order: int | None = None
    identify_min_vaf: float = 90.0
    predictor: str | None = None
    pose_lowpass_hz: float | None = POSE_LOWPASS_HZ


@dataclass
class SplitSection:
    """Without a held-out log, part of the real log is held out.

    ``mode``: ``blocks`` (2 of every 5 consecutive blocks of ``block_s`` [s]) or ``tail``
    (the last ``heldout_fraction`` of the log, cut at a standstill).
    """

    mode: str = "blocks"
    block_s: float = 0.5
    heldout_fraction: float = 0.4
    #: The held-out part is cut again into alternating blocks of this length [s]: one
    #: half ranks and selects, the other (the *test* part) gives every reported figure,
    #: so the numbers a reader sees were not used to choose the effects. 0: no test part.
    test_block_s: float = 1.0


@dataclass
class NoiseSection:
    """Noise-floor estimation (:mod:`napas_gpt.gap.noise`).

    ``band_hz`` / ``nperseg``: first estimate on the raw gap (upper edge < 1: a fraction
    of fs); ``residual_band_hz`` / ``residual_nperseg``: final estimate on the residual of
    the whole library; ``weight_corner_hz``: ``S_eff = S + S(corner)`` bounds the weight of DC.
    """

    band_hz: list[float] = field(default_factory=lambda: [250.0, 0.45])
    nperseg: int = 256
    residual_band_hz: list[float] = field(default_factory=lambda: [20.0, 0.45])
    residual_nperseg: int = 1024
    weight_corner_hz: float = 50.0


@dataclass
class SignificanceSection:
    """The significance rule (:mod:`napas_gpt.gap.selection`).

    ``z_critical``: held-out improvement vs its noise-only std; ``min_step_fraction``: and
    at least this share of the remaining held-out gap above the floor; ``min_explained``:
    an axis whose selected terms explain less of its clear gap is 'unexplained';
    ``gap_excess_min``: a gap is present if its excess energy is at least this share of
    the noise (and z sigma); ``max_effects``: most terms selected (named and generic);
    ``min_axis_share``: a named effect is named on an axis where it explains at least this
    share of what the earlier terms left of the axis' gap (and significantly): small, since
    a learned map's residual that no term models stays in what is left, and an effect
    significant on the test part beside it is still an effect.
    """

    min_step_two_way: float = 0.0
    """Beside a named effect, one below ``min_step_fraction`` is accepted if it also
    predicts the other way round (refitted on the held-out part, it explains the training
    part significantly and by at least this share of what is left there; 0: significance
    both ways is enough): a term that only soaks up the misfit of a larger effect fits each
    path's own misfit and does not carry over both ways."""
    z_critical: float = 5.0
    min_step_fraction: float = 0.2
    min_explained: float = 0.5
    gap_excess_min: float = 0.05
    max_effects: int = 8
    min_axis_share: float = 0.05


@dataclass
class BootstrapSection:
    """Block bootstrap (:mod:`napas_gpt.gap.bootstrap`): ``n_resamples`` draws of blocks of
    ``block_s`` [s], seeded by ``seed``; 0 resamples switches it off."""

    n_resamples: int = 40
    block_s: float = 0.5
    seed: int = 0


@dataclass
class LocalMapSection:
    """Stage 2 (:mod:`napas_gpt.gap.local_map`): loop effects searched beyond the learned
    map's error refitted on each log, on ``axes``, with a cubic B-spline x-y basis of
    ``knot_spacing_m`` [m]; ``enabled: false`` switches it off."""

    enabled: bool = True
    axes: list[str] = field(default_factory=lambda: ["z"])
    knot_spacing_m: float = 0.02


@dataclass
class AttributionSection:
    noise: NoiseSection = field(default_factory=NoiseSection)
    significance: SignificanceSection = field(default_factory=SignificanceSection)
    bootstrap: BootstrapSection = field(default_factory=BootstrapSection)
    local_map: LocalMapSection = field(default_factory=LocalMapSection)


@dataclass
class LocalizeSection:
    """Where the gap lies (:mod:`napas_gpt.gap.localize`).

    ``settling_time`` [s] of standstill after motion labelled 'settling';
    ``display_lowpass_hz``: the time-domain force gap is shown below this [Hz]; ``bands``
    [Hz] edges (inf: Nyquist); ``space_bin`` [m] x-y map bins; ``pitch_range`` [m]: pitch
    search for the coherence regressors.
    """

    settling_time: float = 0.25
    display_lowpass_hz: float = 100.0
    bands: list[float] = field(default_factory=lambda: [0.0, 1.0, 5.0, 20.0, 100.0, math.inf])
    space_bin: float = 0.002
    pitch_range: list[float] = field(default_factory=lambda: [0.015, 0.04])


def _builtin_library() -> dict[str, Any]:
    return {
        name: {"_target_": f"napas_gpt.gap.candidates.{cls.__name__}"}
        for name, cls in BUILTIN.items()
    }


def _generic_library() -> dict[str, Any]:
    return {
        name: {"_target_": f"napas_gpt.gap.generic_candidates.{cls.__name__}"}
        for name, cls in GENERIC.items()
    }


@dataclass
class GapConfig:
    """The whole ``gap`` config.

    ``min_segment_s`` [s]: valid stretches shorter than this are not used. ``candidates``:
    the library, ``name -> {_target_, enabled, <parameters>}``; a given mapping replaces it
    as a whole (:func:`gap_config`). ``generic``: the generic (nuisance) terms a named
    effect must beat (:mod:`napas_gpt.gap.generic_candidates`), same layout, merged key by
    key (``generic.static_map.enabled=false`` drops one).
    """

    sim: SimSection = field(default_factory=SimSection)
    split: SplitSection = field(default_factory=SplitSection)
    min_segment_s: float = 0.05
    attribution: AttributionSection = field(default_factory=AttributionSection)
    localize: LocalizeSection = field(default_factory=LocalizeSection)
    candidates: dict[str, Any] = field(default_factory=_builtin_library)
    generic: dict[str, Any] = field(default_factory=_generic_library)


def register_configs(cs: Any) -> None:
    """Store :class:`GapConfig` in Hydra's ConfigStore ``cs`` as ``gap/base_gap``."""
    cs.store(group="gap", name="base_gap", node=GapConfig)


def _merge(cls: type, user: Mapping[str, Any], where: str) -> Any:
    """``user`` overlaid on the defaults of ``cls``; unknown keys / bad values: NapasError."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(cls), user)
        return OmegaConf.to_object(merged)
    except ConfigKeyError as err:
        raise NapasError(f"{where}: unknown key '{err.full_key or err.key}'") from None
    except OmegaConfBaseException as err:
        msg = str(err.msg if getattr(err, "msg", None) else err).splitlines()[0]
        raise NapasError(f"{where}: bad value for '{err.full_key}': {msg}") from None


def _plain(config: Mapping[str, Any] | DictConfig) -> dict[str, Any]:
    if isinstance(config, DictConfig):
        out = OmegaConf.to_container(config, resolve=True)
        assert isinstance(out, dict)
        return out
    return copy.deepcopy(dict(config))


def section(cls: type[Section], config: Any, where: str) -> Section:
    """A config section as its dataclass: ``config`` (an instance, a mapping or None)
    overlaid on the defaults of ``cls``; ``where`` names it in errors (``gap.sim``)."""
    if isinstance(config, cls):
        return config
    if config is None:
        return cls()
    return _merge(cls, _plain(config), where)


def gap_config(config: GapConfig | Mapping[str, Any] | DictConfig | None) -> GapConfig:
    """The diagnosis config: :class:`GapConfig` defaults overlaid with ``config``.

    ``candidates`` is replaced as a whole when given (so a config lists exactly the
    library it wants); every other section merges key by key.
    """
    if isinstance(config, GapConfig) or config is None:
        return section(GapConfig, config, "gap config")
    user = _plain(config)
    candidates = user.pop("candidates", None)
    out = _merge(GapConfig, user, "gap config")
    if candidates is not None:
        out.candidates = dict(candidates)
    return out


def merged_config(config: GapConfig | Mapping[str, Any] | DictConfig | None) -> dict[str, Any]:
    """:func:`gap_config` as plain containers (what a report or a log can store)."""
    out = OmegaConf.to_container(OmegaConf.structured(gap_config(config)), resolve=True)
    assert isinstance(out, dict)
    return out
