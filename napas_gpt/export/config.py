"""``conf/export.yaml``'s schema (``scripts/export.py``): source, formats, build, check.

:class:`ExportConfig` takes its defaults from the exporter's own constants, so the YAML
file only selects it (``defaults: [base_export, _self_]``) and adds Hydra's run dir.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from napas_gpt.data.statistics import CLAMP_FACTOR
from napas_gpt.export.pipeline import FORMATS, N_CHECK, PARITY_RTOL

__all__ = ["CheckConfig", "ExportConfig", "register_configs"]


@dataclass
class CheckConfig:
    """Parity check of every artifact: ``n`` random inputs uniform in the training-domain
    box, seeded with ``seed``; passes when ``max |y - y_ref| <= rtol * max |y_ref|``."""

    n: int = N_CHECK
    rtol: float = PARITY_RTOL
    seed: int = 0


@dataclass
class ExportConfig:
    """``spec``: a ``predictor_spec.pt``; ``run``: a training run dir (its spec, else its
    exact ``model.pt``); exactly one of them. ``out``: output folder (None: the Hydra run
    dir). ``formats``: subset of :data:`~napas_gpt.export.pipeline.FORMATS`.
    ``compile_c``: also build and check ``libnapas_ff.so``; ``c_flags``: extra compiler
    flags. ``clamp_factor``: exact model only, ``|output|`` bound in ``max |y_train|``."""

    spec: str | None = None
    run: str | None = None
    out: str | None = None
    formats: list[str] = field(default_factory=lambda: list(FORMATS))
    compile_c: bool = True
    c_flags: list[str] = field(default_factory=list)
    clamp_factor: float = CLAMP_FACTOR
    check: CheckConfig = field(default_factory=CheckConfig)


def register_configs(cs: Any) -> None:
    """Store ``base_export`` (the schema of ``conf/export.yaml``) in Hydra's ConfigStore."""
    cs.store(name="base_export", node=ExportConfig)
