"""The main job: the paper's pipeline end to end on the digital twin.

python scripts/reproduce.py                      # report.md in outputs/reproduce/<date>/<time>/
python scripts/reproduce.py ablation.kernels=[linear_rbf_periodic] data.n_train=1000
"""

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from napas_gpt.config import register_all
from napas_gpt.errors import exit_on_user_error
from napas_gpt.pipeline import reproduce

register_all()  # the structured configs conf/ extends, before Hydra composes


@hydra.main(config_path="../conf", config_name="reproduce", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> None:
    out = HydraConfig.get().runtime.output_dir
    summary = reproduce(cfg, out)
    print(f"report: {out}/report.md ({summary['total_seconds']:.0f} s)")


if __name__ == "__main__":
    main()
