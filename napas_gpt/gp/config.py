"""The GP stage's configuration: ``train`` (Adam) and ``model`` (exact / SR / SGPR).

The dataclasses here (and :class:`~napas_gpt.gp.train.TrainConfig`) are the one source of
every default: :func:`register_configs` puts them into Hydra's ConfigStore as
``train/base_adam`` and ``model/base_model``, and the YAML files under ``conf/train`` and
``conf/model`` only select them and name a variant (``defaults: [base_model, _self_]``).
:func:`train_config` and :func:`model_config` turn a composed (or hand-made) config back
into the dataclasses, refusing unknown keys with a one-line :class:`NapasError`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

from omegaconf import DictConfig, OmegaConf

from napas_gpt.data.statistics import CLAMP_FACTOR, DOMAIN_MARGIN_LENGTHSCALES
from napas_gpt.errors import NapasError, whole_number
from napas_gpt.gp.selection import SELECTION_METHODS
from napas_gpt.gp.train import TrainConfig

__all__ = [
    "MODEL_NAMES",
    "SPARSE_MODELS",
    "ModelConfig",
    "model_config",
    "register_configs",
    "train_config",
]

SPARSE_MODELS: tuple[str, ...] = ("sr", "sgpr")
MODEL_NAMES: tuple[str, ...] = ("exact", *SPARSE_MODELS)


@dataclass
class ModelConfig:
    """``cfg.model``: which GP, and for the sparse ones how to build it.

    ``name``: ``exact`` | ``sr`` (Subset of Regressors on ``num_inducing`` points chosen by
    ``selection``, the exact model's hyperparameters or, with ``train_hypers``, ``sr_iter``
    Adam steps at ``sr_lr`` on the SR evidence) | ``sgpr`` (Titsias' bound, ``sgpr_iter``
    Adam steps at ``lr``, started from ``sgpr_init`` points for ``selection: sgpr``).
    ``n_candidates`` / ``top_k``: random subsets tried / re-fitted by ``random_best_of``.
    ``sparse_points``: training points of the sparse model (SGPR bound, SR weights), the
    exact model's ``data.n_train`` points and more of the training repetitions (outside the
    selection split), at most all of them; None: the exact model's points. A sparse model
    costs O(N M^2), so it can use every point of a map the exact GP can only subsample.
    ``exact_checkpoint``: ``model.pt`` of an exact run on the same data and split (None:
    train it here). ``selection_points``: size of the selection split (leftover training
    repetition points). ``seed``: None takes ``data.seed``. ``clamp_factor``: exported
    ``|output|`` bound in multiples of ``max |y_train|``; ``domain_margin``: the exported
    out-of-domain box widens the training min / max by this many RBF lengthscales.
    The exact model uses none of the sparse keys (``conf/model/exact.yaml`` sets
    ``num_inducing`` and ``selection`` to null).
    """

    name: str
    num_inducing: int | None = 200
    selection: str | None = "sgpr"
    n_candidates: int = 1000
    top_k: int = 5
    train_hypers: bool = False
    sr_iter: int = 100
    sr_lr: float = 0.01
    sgpr_iter: int = 300
    lr: float = 0.01
    sgpr_init: str = "kmeans"
    exact_checkpoint: str | None = None
    selection_points: int = 1000
    sparse_points: int | None = None
    seed: int | None = None
    clamp_factor: float = CLAMP_FACTOR
    domain_margin: float = DOMAIN_MARGIN_LENGTHSCALES


def _section(cfg: DictConfig | dict[str, Any], key: str) -> dict[str, Any]:
    node = cfg.get(key) if hasattr(cfg, "get") else None
    if node is None:
        return {}
    raw = OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node
    if not isinstance(raw, dict):
        raise NapasError(f"{key}: expected a mapping, got {type(raw).__name__}")
    return raw


def _build(cls: type, raw: dict[str, Any], key: str) -> Any:
    known = {f.name for f in fields(cls)}
    unknown = set(raw) - known
    if unknown:
        raise NapasError(f"{key}: unknown key(s) {', '.join(sorted(map(str, unknown)))}")
    try:
        return cls(**raw)
    except TypeError as err:  # a required key missing
        raise NapasError(f"{key}: {err}") from None


def train_config(cfg: DictConfig | dict[str, Any]) -> TrainConfig:
    """``cfg.train`` as a :class:`TrainConfig` (missing keys take the dataclass defaults)."""
    return _build(TrainConfig, _section(cfg, "train"), "train")


def model_config(cfg: DictConfig | dict[str, Any]) -> ModelConfig:
    """``cfg.model`` as a checked :class:`ModelConfig`; ``seed`` None -> ``cfg.data.seed``."""
    mc: ModelConfig = _build(ModelConfig, _section(cfg, "model"), "model")
    if mc.name not in MODEL_NAMES:
        raise NapasError(f"model.name={mc.name!r}; valid: {', '.join(MODEL_NAMES)}")
    if mc.name in SPARSE_MODELS:
        if mc.selection not in SELECTION_METHODS:
            raise NapasError(
                f"model.selection={mc.selection!r}; valid: {', '.join(SELECTION_METHODS)}"
            )
        if mc.num_inducing is None:
            raise NapasError(f"model.num_inducing must be set for model {mc.name}")
        if mc.sgpr_init not in SELECTION_METHODS or mc.sgpr_init == "sgpr":
            valid = [m for m in SELECTION_METHODS if m != "sgpr"]
            raise NapasError(f"model.sgpr_init={mc.sgpr_init!r}; valid: {', '.join(valid)}")
        for key in ("n_candidates", "top_k"):
            if whole_number(getattr(mc, key), key, "model") < 1:
                raise NapasError(f"model: {key} must be >= 1, got {getattr(mc, key)}")
        whole_number(mc.selection_points, "selection_points (0: no selection split)", "model")
    if mc.seed is None:
        data = _section(cfg, "data")
        if data.get("seed") is None:
            raise NapasError("model.seed is null and there is no data.seed to take it from")
        mc.seed = whole_number(data["seed"], "seed", "data")
    return mc


def register_configs(cs: Any) -> None:
    """Store the schemas of ``conf/train`` and ``conf/model`` in Hydra's ConfigStore ``cs``."""
    cs.store(group="train", name="base_adam", node=TrainConfig)
    cs.store(group="model", name="base_model", node=ModelConfig)
