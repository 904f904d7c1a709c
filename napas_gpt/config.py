"""Structured configs of the package in Hydra's ConfigStore.

The YAML files under ``conf/`` extend these dataclasses (``defaults: [base_<group>, _self_]``),
so each default has one home: its dataclass. Call :func:`register_all` before Hydra
composes a config (the scripts do it at import); it is idempotent.
"""

from __future__ import annotations

from hydra.core.config_store import ConfigStore

from napas_gpt.gap.config import register_configs as register_gap

__all__ = ["register_all"]


def register_all() -> None:
    """Store every structured config of the package in ``ConfigStore.instance()``."""
    cs = ConfigStore.instance()
    register_gap(cs)
