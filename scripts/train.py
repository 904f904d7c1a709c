"""Train a GP disturbance model. Kernel ablation (paper Table 1) as a Hydra multirun:

python scripts/train.py -m kernel=rbf,linear_rbf,linear_rbf_periodic
python scripts/train.py data.path=my_grid.mat kernel=linear_rbf_periodic train.device=cuda
python scripts/train.py data.path=lab_grid.mat data.mapping=lab_example   # a lab's own file
"""

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from napas_gpt.config import register_all
from napas_gpt.errors import exit_on_user_error
from napas_gpt.export.training_run import train_and_export

register_all()


@hydra.main(config_path="../conf", config_name="train", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> float:
    metrics = train_and_export(cfg, HydraConfig.get().runtime.output_dir)
    print(
        f"{metrics['kernel']} ({metrics['model']}): BFR {metrics['bfr_val']:.2f} % on the held-out repetition"
    )
    return metrics["bfr_val"]


if __name__ == "__main__":
    main()
