"""Run the paper's grid experiment on the twin and write the canonical dataset.

python scripts/generate.py out=grid.npz            # or out=grid.mat for MATLAB
python scripts/generate.py twin.effects.tilt_trend.enabled=false grid.repetitions=3
"""

import hydra
from omegaconf import DictConfig

from napas_gpt.config import register_all
from napas_gpt.data.dataset import save_dataset
from napas_gpt.data.statistics import repeat_deviation
from napas_gpt.errors import exit_on_user_error
from napas_gpt.twin.grid import GridSpec, grid_experiment
from napas_gpt.twin.plant import build_twin

register_all()


@hydra.main(config_path="../conf", config_name="generate", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> None:
    ds = grid_experiment(build_twin(cfg.twin), GridSpec(**cfg.grid), seed=int(cfg.seed))
    path = save_dataset(ds, cfg.out)
    mad = repeat_deviation(ds, 0, 1) if cfg.grid.repetitions > 1 else float("nan")
    print(
        f"wrote {path}: {len(ds)} points, {cfg.grid.repetitions} repetitions, repeat deviation {mad:.3f} N"
    )


if __name__ == "__main__":
    main()
