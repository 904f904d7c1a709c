"""Calibrate the machine preset ``twin=napas_machine`` to the paper's Tables 2-3.

python scripts/calibrate_twin.py predictor=outputs/reproduce/.../predictor/predictor.pt
python scripts/calibrate_twin.py predictor=p.pt preset=/tmp/napas_machine.yaml grid_points=5

Prints the achieved table beside the paper's and writes the preset (default
``conf/twin/napas_machine.yaml``) atomically; the validation run of the fitted preset
goes to the run folder. The logic is :func:`napas_gpt.sim.calibration.calibrate`.
"""

import sys
import time

import hydra
from omegaconf import DictConfig

from napas_gpt.config import register_all
from napas_gpt.errors import exit_on_user_error
from napas_gpt.sim.calibration import calibrate

register_all()


@hydra.main(config_path="../conf", config_name="calibrate_twin", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> None:
    t0 = time.perf_counter()
    command = "python scripts/calibrate_twin.py " + " ".join(sys.argv[1:])
    result = calibrate(
        cfg,
        str(cfg.predictor),
        cfg.out_dir,
        hydra.utils.to_absolute_path(str(cfg.preset)),
        grid_points=int(cfg.grid_points),
        command=command.strip(),
    )
    print(result.table)
    print("scales: " + ", ".join(f"{k} {v:.3g}" for k, v in result.scales.items()))
    stages = ", ".join(f"{k} {v:.1f} s" for k, v in result.seconds.items())
    print(f"wrote {result.preset} in {time.perf_counter() - t0:.1f} s ({stages})")


if __name__ == "__main__":
    main()
