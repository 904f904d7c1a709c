"""Export a trained GP predictor (TorchScript, torch.export, C) and verify every artifact.

python scripts/export.py run=outputs/train/2026-12-13/10-00-00
python scripts/export.py spec=path/to/predictor_spec.pt out=deploy formats=[torchscript,c]

See conf/export.yaml for the options and napas_gpt.export.pipeline for what is written.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from napas_gpt.config import register_all
from napas_gpt.errors import NapasError, exit_on_user_error
from napas_gpt.export.pipeline import export_all

register_all()


def _str_list(value: object, key: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    raw = OmegaConf.to_container(value) if OmegaConf.is_config(value) else value
    if not isinstance(raw, (list, tuple)):
        raise NapasError(f"{key} must be a list, got {raw!r}")
    return [str(v) for v in raw]


@hydra.main(config_path="../conf", config_name="export", version_base="1.3")
@exit_on_user_error
def main(cfg: DictConfig) -> None:
    if (cfg.spec is None) == (cfg.run is None):
        raise NapasError(
            "give exactly one of spec=<predictor_spec.pt> or run=<training run dir>"
            + (" (got both)" if cfg.spec is not None else "")
        )
    kind, source = ("spec", cfg.spec) if cfg.spec is not None else ("run", cfg.run)
    out = cfg.out if cfg.out is not None else HydraConfig.get().runtime.output_dir
    result = export_all(
        str(source),
        out,
        source_kind=kind,
        clamp_factor=float(cfg.clamp_factor),
        formats=_str_list(cfg.formats, "formats"),
        compile_c=bool(cfg.compile_c),
        c_flags=_str_list(cfg.c_flags, "c_flags"),
        n_check=int(cfg.check.n),
        rtol=float(cfg.check.rtol),
        seed=int(cfg.check.seed),
    )
    info = result.manifest["spec"]
    print(f"exported {info['kernel']} predictor (M={info['n_inducing']}) to {out}")
    for key, path in result.items():
        if key in result.parity:
            status = f"parity {result.parity[key]:.2e}"
        elif key in result.unverified:
            status = f"NOT verified: {result.unverified[key]}"
        else:
            status = ""
        print(f"  {key:<13} {path}  {status}".rstrip())


if __name__ == "__main__":
    main()
