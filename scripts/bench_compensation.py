"""Closed-loop check of the exported compensation feedforward (issue 12, items 4 and 6).

For each case (a twin loop effect at its default magnitude, ``scripts/bench_gap.py``'s
case maker): fly the training and held-out logs, diagnose them
(:func:`napas_gpt.gap.diagnose`), turn the report into a compensation
(:func:`napas_gpt.gap.compensation.compensation_from_report`), export it next to a GP
spec with :func:`napas_gpt.export.pipeline.export_all` (every format, parity-checked),
load the chosen artifact and fly the training trajectory again with its compensation
function. The oracle compensation (the twin's true effect parameters,
:func:`napas_gpt.sim.compensation.oracle_compensation`) is exported and flown the same
way. All runs share the noise realisation and fly the sim's static feedforward (the
"ideal GP": the twin's static disturbance); the exported GP of the carrier spec is not
flown (it is a one-point placeholder: only its compensation is under test).

Printed per case: the true z error l2/sqrt(N) [um] without / with the diagnosed / with
the oracle compensation, the reductions and the ratio diagnosed / oracle.

    python scripts/bench_compensation.py                      # full ~10 s logs
    python scripts/bench_compensation.py --quick --cases force_crosstalk --artifact c_library
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from napas_gpt.export.pipeline import export_all
from napas_gpt.gap import diagnose
from napas_gpt.gap.compensation import compensation_from_report, log_reference_signals
from napas_gpt.sim.compensation import oracle_compensation
from napas_gpt.sim.control import design_controller
from napas_gpt.sim.loop import simulate
from napas_gpt.sim.reference import Reference
from napas_gpt.sim.twin_plant import plant_from_twin
from napas_gpt.testing import carrier_spec

ROOT = Path(__file__).resolve().parents[1]


def load_bench_gap() -> Any:
    """scripts/bench_gap.py as a module (its case maker and twin)."""
    spec = importlib.util.spec_from_file_location("bench_gap", ROOT / "scripts" / "bench_gap.py")
    module = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    sys.modules["bench_gap"] = module
    spec.loader.exec_module(module)
    return module


def z_rms_um(result: Any) -> list[float]:
    """True z tracking error l2/sqrt(N) [um] of each batch element."""
    err = (result.ref[..., 2] - result.q[..., 2]).numpy()
    return [float(v) for v in 1e6 * np.sqrt(np.mean(err**2, axis=-1))]


def run_case(bench: Any, name: str, quick: bool, artifact: str, out: Path) -> dict[str, Any]:
    """One case: diagnose, export both compensations, fly none / diagnosed / oracle."""
    case = bench.make_case(name, quick=quick, seed=1)
    t0 = time.perf_counter()
    report = diagnose(case.train, case.heldout, static_model=case.learned)
    t_diag = time.perf_counter() - t0
    signals = log_reference_signals(case.train)
    diagnosed = compensation_from_report(report, signals)
    twin = bench.make_twin()
    plant = plant_from_twin(twin, effects=[bench.PLUG_INS[name]()])
    controller = design_controller()
    oracle = oracle_compensation(plant, controller.masses, signals)
    paths = {}
    for label, comp in (("diagnosed", diagnosed), ("oracle", oracle)):
        spec = carrier_spec(comp)
        result = export_all(spec, out / label)
        paths[label] = result[artifact]
    train_traj, _ = bench.trajectories(quick)
    learned = twin.static_disturbance  # the ideal GP: the sim's static model, every effect
    runs = simulate(
        Reference.from_trajectory(train_traj),
        controller,
        plant,
        feedforward=[learned] * 3,
        compensation=[None, str(paths["diagnosed"]), str(paths["oracle"])],
        seed=110,
        shared_noise=True,
    )
    none_um, diag_um, oracle_um = z_rms_um(runs)
    red_d = 100 * (1 - diag_um / none_um)
    red_o = 100 * (1 - oracle_um / none_um)
    return {
        "case": name,
        "selected": report.selected,
        "terms": [t.label() for t in diagnosed.terms],
        "oracle_terms": [t.label() for t in oracle.terms],
        "not_compensable": diagnosed.not_compensable,
        "none_um": none_um,
        "diagnosed_um": diag_um,
        "oracle_um": oracle_um,
        "reduction_diagnosed_pct": red_d,
        "reduction_oracle_pct": red_o,
        "ratio_pct": 100 * red_d / red_o if red_o else float("nan"),
        "diagnose_s": t_diag,
        "ood_fraction": runs.info.get("compensation_out_of_domain_fraction"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", default="force_crosstalk,eddy_damping")
    parser.add_argument("--quick", action="store_true", help="~4 s logs instead of ~10 s")
    parser.add_argument(
        "--artifact",
        default="c_library",
        choices=["spec", "torchscript", "torch_export", "c_library"],
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    bench = load_bench_gap()
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases.split(","):
            row = run_case(bench, name, args.quick, args.artifact, Path(tmp) / name)
            print(f"{row['case']}: selected {row['selected']}")
            for term in row["terms"]:
                print(f"  diagnosed {term}")
            for term in row["oracle_terms"]:
                print(f"  oracle    {term}")
            print(
                f"  z l2/sqrt(N): none {row['none_um']:.4f} um, diagnosed {row['diagnosed_um']:.4f}"
                f" um ({row['reduction_diagnosed_pct']:.1f} %), oracle {row['oracle_um']:.4f} um"
                f" ({row['reduction_oracle_pct']:.1f} %); diagnosed/oracle {row['ratio_pct']:.1f} %;"
                f" compensation out of domain {row['ood_fraction']}; diagnose {row['diagnose_s']:.1f} s"
            )


if __name__ == "__main__":
    main()
