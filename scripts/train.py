"""Train a GP disturbance model. Kernel ablation (paper Table 1) as a Hydra multirun:

python scripts/train.py -m kernel=rbf,linear_rbf,linear_rbf_periodic
python scripts/train.py data.path=my_grid.mat kernel=linear_rbf_periodic train.device=cuda
python scripts/train.py data.path=lab_grid.mat data.mapping=lab_example   # a lab's own file
"""

import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig

from napas_gpt.config import register_all
from napas_gpt.errors import NapasError, exit_on_user_error
from napas_gpt.export.training_run import train_and_export
from napas_gpt.report.tables import record_failed_job

register_all()


@hydra.main(config_path="../conf", config_name="train", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> float:
    hydra_cfg = HydraConfig.get()
    try:
        metrics = train_and_export(cfg, hydra_cfg.runtime.output_dir)
    except NapasError as err:
        if hydra_cfg.mode != RunMode.MULTIRUN:
            raise
        # One failed member must not end the sweep: the rest run, the summary lists it.
        record_failed_job(hydra_cfg.runtime.output_dir, list(hydra_cfg.overrides.task), err)
        print(f"error: job {hydra_cfg.job.num}: {err}", file=sys.stderr)
        return float("nan")
    print(
        f"{metrics['kernel']} ({metrics['model']}): BFR {metrics['bfr_val']:.2f} % on the held-out repetition"
    )
    return metrics["bfr_val"]


if __name__ == "__main__":
    main()
