"""The main job (napas_gpt.pipeline.reproduce, scripts/reproduce.py) end to end, shrunk.

A coarse grid, a few Adam steps and short trajectories: this checks that every section
runs on the previous one's files and lands in report.md and summary.json, not the paper's
numbers (those are the full-size run's, docs/benchmarks.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from napas_gpt.config import register_all
from napas_gpt.pipeline import reproduce
from napas_gpt.validation_report import _flown_before

ROOT = Path(__file__).resolve().parents[1]

SHORT_MOVE = "{vmax:0.02,amax:0.3,jmax:8.0,dmax:300.0,dwell:0.3,lead_in:0.3,lead_out:0.3"
OVERRIDES = [
    "grid.step=0.01",
    "grid.repetitions=3",
    "data.n_train=150",
    "train.max_iter=3",
    "train.warm_start_points=0",
    "train.progress=false",
    "ablation.kernels=[rbf,linear_rbf_periodic]",
    "ablation.data_sizes=[80]",
    "ablation.init_default_sizes=[80]",
    "sparse.methods=[random_best_of]",
    "sparse.sizes=[20]",
    "sparse.method_sizes={}",
    "+sparse.model.n_candidates=10",
    "+sparse.model.selection_points=30",
    "sparse.deploy.selection=random_best_of",
    "sparse.deploy.num_inducing=20",
    "validation.paper_predictor.kernel=rbf",
    "validation.paper_predictor.num_inducing=20",
    "trajectory.vmax=0.01",
    "trajectory.waypoints=[[0.02,0.02],[0.02,0.04]]",
    "trajectory.dwell=0.2",
    "trajectory.lead_in=0.2",
    "trajectory.lead_out=0.3",
    f"validation.diagnosis.heldout={SHORT_MOVE},waypoints:[[0.03,0.06],[0.05,0.06]]}}",
    f"gap_demo.trajectories.train={SHORT_MOVE},waypoints:[[0.02,0.02],[0.06,0.02],[0.06,0.06]]}}",
    f"gap_demo.trajectories.heldout={SHORT_MOVE},waypoints:[[0.08,0.08],[0.04,0.08],[0.08,0.04]]}}",
]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        register_all()
        with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
            cfg = compose(config_name="reproduce", overrides=OVERRIDES)
        out = tmp_path_factory.mktemp("reproduce")
        summary = reproduce(cfg, out)
    finally:
        torch.set_num_threads(threads)
    return out, summary


def test_report_has_every_section_and_its_figures(run):
    out, summary = run
    report = (out / "report.md").read_text()
    for title in (
        "1. Grid experiment",
        "2. Spatial analysis",
        "3. Kernel ablation",
        "4. Real-time predictor",
        "5. Exported predictors",
        "6. Closed-loop validation",
        "7. Sim-to-real gap diagnosis",
    ):
        assert f"## {title}" in report
    for line in report.splitlines():
        if line.startswith("!["):
            figure = line.split("](", 1)[1].rstrip(")")
            assert (out / figure).is_file(), figure
    assert json.loads((out / "summary.json").read_text())["total_seconds"] > 0
    assert [r["kernel"] for r in summary["ablation"]] == ["rbf", "linear_rbf_periodic"]
    assert "BFR % at N=80" in report and (out / "fig_ablation_size.png").is_file()
    # The ablation again from gpytorch's default start, beside the physics one and the paper.
    assert "BFR % (init=physics) | BFR % (init=default) | paper Table 1" in report
    assert "Closer to the paper's Table 1 at N=80: **init=" in report


def test_sections_use_the_previous_sections_files(run):
    out, summary = run
    (row,) = summary["sparse"]
    assert row["selection"] == "random_best_of" and row["num_inducing"] == 20
    predictor = Path(summary["export"]["paths"]["torchscript"])
    assert predictor.is_file() and predictor.parent == out / "predictor"
    assert summary["simulation"]["predictor"] == str(predictor)
    assert summary["simulation"]["gp_ran"] is True
    # Section 6 flies the paper's predictor class beside the deployed GP, on the machine preset.
    sim = summary["simulation"]
    assert sim["extra_predictors"]["gp_paper"].startswith(str(out / "predictor_paper"))
    assert sim["reduction_l2_gp_paper_pct"] is not None and sim["l2_gp_paper"] > 0
    assert set(sim["enabled_loop_effects"]) >= {"force_crosstalk", "eddy_damping"}
    assert (out / "sim" / "log_gp_paper.npz").is_file()
    assert "paper's class" in (out / "report.md").read_text()
    gap = summary["gap"]
    assert gap["expected"] == "eddy_damping"
    assert (out / "gap" / "gap_report.json").is_file()
    assert (out / "gap" / "log_train.npz").is_file() and (out / "gap" / "log_heldout.npz").is_file()
    diag = json.loads((out / "gap" / "gap_report.json").read_text())
    assert diag["top_effect"] == gap["top_effect"] and diag["selected"] == gap["selected"]


def test_the_diagnosed_effects_are_compensated_and_flown_again(run):
    """Section 7 closes the loop: the diagnosis' effects exported as a compensation next to
    the GP and flown again (GP alone | GP + compensation | oracle)."""
    out, summary = run
    gap = summary["gap"]
    if not (gap["selected"] or gap["compensation"]):
        pytest.skip("the shrunk run named no effect to compensate")
    comp = json.loads((out / "gap" / "compensation_metrics.json").read_text())
    assert (out / "gap" / "compensated" / "predictor.pt").is_file()
    for v in ("none", "gp", "comp", "oracle"):
        assert comp[f"l2_{v}"] > 0 and comp[f"l2_x_{v}"] >= 0
    assert comp["terms"], "a named eddy damping must give compensation terms"
    assert "GP + compensation" in (out / "report.md").read_text()


def test_the_validation_is_diagnosed_on_its_own_logs(run):
    """Section 6b: the diagnosis reads the validation's feedforward-on log of the paper's
    predictor class and a held-out flight on the same machine, and its compensation (or the
    reason there is none) is reported."""
    out, summary = run
    diag = summary["validation_diagnosis"]
    assert diag["variant"] == "gp_paper"
    report = json.loads((out / "sim" / "gap" / "gap_report.json").read_text())
    assert report["top_effect"] == diag["top_effect"] and "per_axis" in report
    assert (out / "sim" / "gap" / "log_heldout.npz").is_file()
    comp = json.loads((out / "sim" / "gap" / "compensation_metrics.json").read_text())
    assert "terms" in comp and "not_compensable" in comp
    if comp["terms"]:
        assert comp["l2_comp"] > 0 and comp["l2_oracle"] > 0
        metrics = json.loads((out / "sim" / "metrics.json").read_text())
        assert metrics["l2_comp"] == comp["l2_comp"] and "reduction_l2_comp_pct" in metrics
        assert metrics["l2_oracle_every_effect"] == comp["l2_oracle"]
    if comp["terms"]:
        header = (out / "sim" / "gap" / "compensated" / "napas_ff.h").read_text()
        assert "int napas_ff_compensation(const double ref[24], double out[6]);" in header
    for axis, fit in comp["map_correction"].items():
        # learned from a second flight of the path, not from the run it is judged on
        assert fit["seed"] == 102 and (out / "sim" / "gap" / "log_map_learning.npz").is_file()
        assert fit["supported_nodes"] > 0 and fit["table_rms"] > 0, axis
        assert any(t.startswith("static_map_per_log") for t in comp["terms"])
    text = (out / "report.md").read_text()
    assert "## 6b. Why the paper's class removes about half" in text
    # the preset's loop effects (ground truth) beside what the diagnosis says of each
    assert "| `eddy_damping` |" in text and "| `force_crosstalk` |" in text


def test_the_compensated_flight_reuses_the_validation_runs(run):
    """6b flies only the compensated GP and the oracle; none and the GP come from the
    validation's metrics and logs (same seed, shared noise)."""
    out, summary = run
    validation = summary["simulation"]
    before = _flown_before(validation, out / "sim", "gp_paper")
    assert before["l2_none"] == validation["l2_none"]
    assert before["l2_gp"] == validation["l2_gp_paper"]
    assert before["l2cv_gp"] == validation["l2cv_gp_paper"]
    assert before["l2_x_gp"] > 0 and before["l2_y_none"] > 0
