"""Train on the twin's full-stroke map (conf/full_stroke.yaml): exact GP on a subsample,
SGPR on every point, SR on the SGPR points (the deployable predictor); print their
held-out BFR and wall times.

python scripts/full_stroke.py
python scripts/full_stroke.py data.path=my_full_map.npz train.device=cuda
"""

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from napas_gpt.config import register_all
from napas_gpt.data.lab import mapped_dataset
from napas_gpt.errors import exit_on_user_error
from napas_gpt.export.training_run import train_and_export
from napas_gpt.twin.source import dataset_from_config

register_all()


@hydra.main(config_path="../conf", config_name="full_stroke", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> float:
    out = HydraConfig.get().runtime.output_dir
    dataset = mapped_dataset(cfg.data) or dataset_from_config(cfg)
    m = train_and_export(cfg, out, dataset)
    sel = m["selection_seconds"]
    print(f"{len(dataset)} points; held-out repetition {m['val_experiment']} ({m['n_val']} points)")
    print("| model | training points | held-out BFR (%) | fit (s) |\n|---|---|---|---|")
    print(
        f"| exact (subsample) | {m['n_train']} | {m['bfr_exact']:.2f} | {m['exact_fit_seconds']:.0f} |"
    )
    print(
        f"| SGPR M={m['num_inducing']} | {m['n_train_sparse']} | {m['bfr_sgpr']:.2f} | {sel:.0f} |"
    )
    print(
        f"| SR M={m['num_inducing']} on the SGPR points | {m['n_train_sparse']} | "
        f"{m['bfr_val']:.2f} | {m['fit_seconds'] - sel:.0f} (after SGPR) |"
    )
    print(f"wrote {out}")
    return m["bfr_val"]


if __name__ == "__main__":
    main()
