"""Train on the twin's full-stroke map (conf/full_stroke.yaml): exact GP on a subsample,
SGPR on every point (exported), SR with the exact hyperparameters on the SGPR points;
print their held-out BFR and wall times.

python scripts/full_stroke.py
python scripts/full_stroke.py data.path=my_full_map.npz train.device=cuda
"""

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from napas_gpt.config import register_all
from napas_gpt.errors import exit_on_user_error
from napas_gpt.export.training_run import train_and_export
from napas_gpt.twin.source import dataset_from_config

register_all()


@hydra.main(config_path="../conf", config_name="full_stroke", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> float:
    out = HydraConfig.get().runtime.output_dir
    dataset = dataset_from_config(cfg)
    m = train_and_export(cfg, out, dataset)
    sel, n_sp, M = m["selection_seconds"], m["n_train_sparse"], m["num_inducing"]
    sgpr_run = m["model"] == "sgpr"
    bfr_sgpr = m["bfr_val"] if sgpr_run else m.get("bfr_sgpr")
    bfr_sr = m.get("bfr_sr_exact_hypers") if sgpr_run else m["bfr_val"]
    sr_s = m.get("bfr_sr_exact_hypers_seconds") if sgpr_run else m["fit_seconds"] - sel
    print(f"{len(dataset)} points; held-out repetition {m['val_experiment']} ({m['n_val']} points)")
    print("| model | training points | held-out BFR (%) | fit (s) |\n|---|---|---|---|")
    print(
        f"| exact (subsample) | {m['n_train']} | {_f(m['bfr_exact'])} | {_s(m['exact_fit_seconds'])} |"
    )
    print(f"| SGPR M={M}{' (exported)' * sgpr_run} | {n_sp} | {_f(bfr_sgpr)} | {_s(sel)} |")
    print(
        f"| SR M={M}, exact hyperparameters, SGPR points{' (exported)' * (not sgpr_run)} | "
        f"{n_sp} | {_f(bfr_sr)} | {_s(sr_s)} after SGPR |"
    )
    print(f"wrote {out}")
    return m["bfr_val"]


def _f(bfr: float | None) -> str:
    return "n/a" if bfr is None else f"{bfr:.2f}"


def _s(seconds: float | None) -> str:
    return "loaded" if seconds is None else f"{seconds:.0f}"


if __name__ == "__main__":
    main()
