"""Diagnose the sim-to-real gap of a closed-loop log: where, which effect, how far it shrinks.

python scripts/diagnose.py real=real.npz                       # held-out: last 40 % of it
python scripts/diagnose.py real=a.npz heldout=b.npz sim.predictor=predictor.pt
python scripts/diagnose.py real=a.npz gap.sim.controller_mismatch=use_log gap.sim.fs=null
python scripts/diagnose.py real=a.npz +gap.candidates.my_effect._target_=mylab.MyCandidate
python scripts/diagnose.py real=run42.mat log_mapping=simulink_example   # a lab's own log

Writes gap_report.json, gap_report.md and the figures into the Hydra run directory.
"""

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf

from napas_gpt.config import register_all
from napas_gpt.data.lab import load_log
from napas_gpt.errors import NapasError, exit_on_user_error
from napas_gpt.gap import diagnose, write_report


def _path(value: object, key: str) -> Path:
    if value is None or str(value) in ("", "???"):
        raise NapasError(f"{key}=<log file> is required")
    path = Path(to_absolute_path(str(value)))
    if not path.is_file():
        raise NapasError(f"{key}: log file {path} does not exist")
    return path


register_all()  # the structured configs conf/ extends, before Hydra composes


@hydra.main(config_path="../conf", config_name="diagnose", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> None:
    out = HydraConfig.get().runtime.output_dir
    mapping = cfg.get("log_mapping")  # a lab's own files: conf/data/log_mapping/<name>.yaml
    real = load_log(_path(OmegaConf.select(cfg, "real", default=None), "real"), mapping)
    heldout = None
    if cfg.get("heldout") is not None:
        heldout = load_log(_path(cfg.heldout, "heldout"), mapping)
    # Top-level `sim.<key>` is a shorthand for gap.sim.<key>; null keeps gap.sim's value.
    shorthand = {k: v for k, v in (cfg.get("sim") or {}).items() if v is not None}
    gap_cfg = OmegaConf.merge(cfg.gap, {"sim": shorthand})
    predictor = gap_cfg.sim.get("predictor")
    if predictor:
        gap_cfg.sim.predictor = to_absolute_path(str(predictor))
    report = diagnose(real, heldout, gap_cfg, progress=bool(cfg.get("progress", True)))
    write_report(report, out)
    print(
        f"top effect: {report.top_effect} (selected: {', '.join(report.selected) or 'none'}); "
        f"held-out gap shrink {report.shrink_text}; report: {out}/gap_report.md"
    )


if __name__ == "__main__":
    main()
