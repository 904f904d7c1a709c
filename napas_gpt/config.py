"""Hydra's ConfigStore entries of every package: call :func:`register_all` before composing.

Each package owns the dataclasses of its config groups and a ``register_configs(cs)``;
the YAML files under ``conf/`` select those schemas (``defaults: [base_..., _self_]``),
so a default lives in one place. Scripts and tests that compose configs call
:func:`register_all` first (it is idempotent).
"""

from __future__ import annotations

from hydra.core.config_store import ConfigStore

from napas_gpt.data import config as data_config
from napas_gpt.export import config as export_config
from napas_gpt.gap import config as gap_config
from napas_gpt.gp import config as gp_config
from napas_gpt.sim import config as sim_config
from napas_gpt.twin import config as twin_config

__all__ = ["register_all"]


def register_all() -> None:
    """Store every package's config schemas in Hydra's global ConfigStore."""
    cs = ConfigStore.instance()
    twin_config.register_configs(cs)
    data_config.register_configs(cs)
    gp_config.register_configs(cs)
    export_config.register_configs(cs)
    sim_config.register_configs(cs)
    gap_config.register_configs(cs)
