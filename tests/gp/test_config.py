"""Tests of napas_gpt.gp.config (and the other packages' schemas it is registered with):
the composed CLI configs take every default from the dataclasses; overrides still work."""

from __future__ import annotations

from dataclasses import asdict

import pytest
from omegaconf import OmegaConf

from napas_gpt.data.config import DataConfig
from napas_gpt.errors import NapasError
from napas_gpt.export.config import ExportConfig
from napas_gpt.gp.config import ModelConfig, model_config, train_config
from napas_gpt.gp.train import TrainConfig


def _plain(node) -> dict:
    return OmegaConf.to_container(node, resolve=True)


def test_train_cli_config_is_the_dataclass_defaults(compose_config):
    cfg = compose_config("train")
    assert cfg.train.warm_start_max_iter == TrainConfig().warm_start_max_iter == 200
    expected = asdict(TrainConfig())
    assert _plain(cfg.train) == expected
    assert train_config(cfg) == TrainConfig()
    assert _plain(cfg.data) == asdict(DataConfig())
    assert _plain(cfg.model) == {
        **asdict(ModelConfig(name="exact")),
        "num_inducing": None,
        "selection": None,
    }


@pytest.mark.parametrize("variant", ["sr", "sgpr"])
def test_sparse_model_variants_only_name_the_model(variant, compose_config):
    cfg = compose_config("train", [f"model={variant}"])
    assert _plain(cfg.model) == asdict(ModelConfig(name=variant))
    mc = model_config(cfg)
    assert mc.name == variant and mc.seed == cfg.data.seed  # seed null -> data.seed


def test_cli_overrides_still_work_and_are_type_checked(compose_config):
    cfg = compose_config(
        "train",
        [
            "train.warm_start_max_iter=7",
            "train.warm_start_points=0",
            "model=sr",
            "model.num_inducing=50",
            "data.n_train=100",
        ],
    )
    tc = train_config(cfg)
    assert tc.warm_start_max_iter == 7 and tc.warm_start_points == 0
    assert model_config(cfg).num_inducing == 50 and cfg.data.n_train == 100
    with pytest.raises(Exception, match="max_iter"):
        compose_config("train", ["train.max_iter=many"])
    with pytest.raises(Exception, match="bogus"):
        compose_config("train", ["train.bogus=1"])


def test_export_and_reproduce_configs_compose(compose_config):
    cfg = compose_config("export", ["spec=a.pt", "check.n=5"])
    expected = asdict(ExportConfig())
    expected.update(spec="a.pt", check={**expected["check"], "n": 5})
    assert _plain(cfg) == expected
    main = compose_config("reproduce")
    assert train_config(main) == TrainConfig() and main.model.name == "exact"


def test_hand_made_configs_are_checked():
    with pytest.raises(NapasError, match="train: unknown key"):
        train_config({"train": {"lr": 0.1, "nope": 1}})
    with pytest.raises(NapasError, match="model.num_inducing must be set"):
        model_config({"model": {"name": "sr", "num_inducing": None}, "data": {"seed": 0}})
    with pytest.raises(NapasError, match="no data.seed"):
        model_config({"model": {"name": "sr"}})
    assert train_config({}) == TrainConfig()


@pytest.mark.parametrize(
    ("model", "expect"),
    [
        ({"sgpr_init": "foo"}, "model.sgpr_init='foo'; valid: "),
        ({"sgpr_init": "sgpr"}, "model.sgpr_init='sgpr'; valid: "),
        ({"top_k": 0}, "model: top_k must be >= 1"),
        ({"n_candidates": -2}, "model: n_candidates must be a whole number"),
        ({"selection_points": -5}, "model: selection_points \\(0: no selection split\\) must be"),
    ],
)
def test_sparse_settings_are_checked_by_their_key(model, expect):
    """A bad sgpr_init was reported as an 'unknown selection method'; top_k=0 and a negative
    selection split were accepted."""
    with pytest.raises(NapasError, match="^" + expect):
        model_config({"model": {"name": "sgpr", **model}, "data": {"seed": 0}})


def test_a_negative_data_seed_is_one_line():
    with pytest.raises(NapasError, match="^data: seed must be a whole number >= 0"):
        model_config({"model": {"name": "exact", "seed": None}, "data": {"seed": -1}})
