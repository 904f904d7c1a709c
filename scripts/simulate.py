"""Closed-loop validation of the GP feedforward on the twin (paper Section 4, Tables 2-3).

python scripts/simulate.py predictor=path/to/predictor.pt        # none, gp and oracle runs
python scripts/simulate.py predictor=null                        # none and oracle only
python scripts/simulate.py predictor=p.pt2 twin.effects.actuator_delay.enabled=true \\
    trajectory.vmax=0.005 control.bandwidth_hz=20 seed=3

Writes metrics.json, log_none.npz, log_gp.npz, log_oracle.npz and fig_validation.png to the
run folder (``out_dir``); the logic is :func:`napas_gpt.sim.experiment.run_validation`.
"""

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from napas_gpt.config import register_all
from napas_gpt.errors import exit_on_user_error
from napas_gpt.sim.experiment import run_validation

register_all()


@hydra.main(config_path="../conf", config_name="simulate", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> None:
    predictor = cfg.get("predictor")
    metrics = run_validation(
        cfg,
        cfg.out_dir,
        None if predictor in (None, "") else str(predictor),
        twin_name=HydraConfig.get().runtime.choices.get("twin"),
    )
    print(f"wrote {cfg.out_dir}/metrics.json")
    if metrics["reduction_l2_pct"] is not None:
        print(
            f"z error l2/sqrt(N): {1e6 * metrics['l2_none']:.3g} um -> {1e6 * metrics['l2_gp']:.3g} um "
            f"with the GP feedforward ({metrics['reduction_l2_pct']:.1f} % reduction; "
            f"oracle {metrics['oracle_reduction_l2_pct']:.1f} %)"
        )


if __name__ == "__main__":
    main()
