"""Import a lab's own log or grid file into the canonical format, through a mapping.

python scripts/import_data.py in=run42.mat mapping=simulink_example out=run42.npz
python scripts/import_data.py in=rec.mat mapping=conf/data/log_mapping/mylab.yaml out=run.npz
python scripts/import_data.py in=grid.mat mapping=lab_example kind=grid out=grid.npz

Prints the summary (duration, rate, ranges per channel in SI units, what was resampled or
defaulted) and writes the canonical .npz / .mat that every other tool reads.
"""

import warnings
from pathlib import Path

import hydra
from hydra.utils import to_absolute_path
from omegaconf import DictConfig, OmegaConf

from napas_gpt.config import register_all
from napas_gpt.data.dataset import save_dataset
from napas_gpt.data.lab import LabDataWarning, import_file
from napas_gpt.data.log import ClosedLoopLog, save_log
from napas_gpt.errors import NapasError, exit_on_user_error

register_all()


@hydra.main(config_path="../conf", config_name="import_data", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> None:
    source = OmegaConf.select(cfg, "in", default=None)
    if source is None or str(source) in ("", "???"):
        raise NapasError("in=<the lab's file> is required")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LabDataWarning)  # the summary lists them
        obj, report = import_file(Path(to_absolute_path(str(source))), cfg.mapping, cfg.kind)
    print(report.summary(obj))
    if cfg.out:
        out = Path(to_absolute_path(str(cfg.out)))
        (save_log if isinstance(obj, ClosedLoopLog) else save_dataset)(obj, out)  # type: ignore[operator]
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
