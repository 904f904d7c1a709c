"""napas_gpt.gap.core (diagnose) end to end on twin logs (a reduced withheld-effect benchmark) and bad input."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest
from gap_helpers import ROOT, synthetic_log

from napas_gpt.data.log import ClosedLoopLog, load_log, save_log
from napas_gpt.errors import NapasError
from napas_gpt.gap import diagnose
from napas_gpt.twin.config import twin_config


def _run(case):
    return diagnose(case.train, case.heldout, static_model=case.learned)


def test_withheld_static_effect_is_found_and_shrinks(ripple_report):
    r = ripple_report
    assert r.top_effect == "magnet_pitch_ripple" and r.selected[0] == "magnet_pitch_ripple"
    assert r.shrink_pct >= 80.0
    assert r.ranking[0]["effect"] == "magnet_pitch_ripple"
    pitch = r.details["selected_params"]["magnet_pitch_ripple"]["pitch"]
    assert abs(pitch - 0.027) < 5e-4  # estimated from the data
    loc = r.localization
    assert set(loc) >= {"by_axis", "by_phase", "by_band", "by_space", "coherence"}
    assert loc["by_axis"]["z"]["gap_present"] and not loc["by_axis"]["x"]["gap_present"]
    assert r.gap_rms_after["z"] < 0.2 * r.gap_rms_before["z"]


def test_nan_segments_are_reported_and_excluded(ripple_report):
    data = ripple_report.details["data"]["real"]
    assert data["nan_segments"] == [[3000, 3400]]
    assert data["excluded_samples"] >= 402
    assert (
        "not interpolated" not in data["handling"] or "nothing is interpolated" in data["handling"]
    )


def test_withheld_dynamic_effect_is_found(quick_case):
    r = _run(quick_case("gain_error"))
    assert r.top_effect == "gain_error" and r.shrink_pct >= 80.0
    params = r.details["selected_params"]["gain_error"]
    assert params["gain_error_z"] == pytest.approx(0.01, rel=0.02)  # the twin's 1 %
    # Its standard error is small and consistent with the truth (noise is the only misfit).
    std = r.details["selected_params_std"]["gain_error"]["gain_error_z"]
    assert 0.0 < std < 1e-4 and abs(params["gain_error_z"] - 0.01) < 5.0 * std


def test_no_gap_gives_none(quick_case):
    r = _run(quick_case("none"))
    assert r.top_effect == "none" and r.selected == [] and r.shrink_pct == 0.0


def test_effect_outside_the_library_is_unexplained(quick_case):
    r = _run(quick_case("out_of_library"))
    assert r.top_effect == "unexplained" and r.selected == []
    assert "z" in r.details["gap_present_axes"]


# ------------------------------------------------------------------------- bad input
def test_log_with_missing_channel(tmp_path, controller):
    log = synthetic_log(controller)
    arrays = {k: getattr(log, k) for k in ("t", "ref", "q", "f_fb", "f_ff")}
    arrays["meta"] = json.dumps(log.meta)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(NapasError, match="missing channel.*q_cm"):
        load_log(tmp_path / "bad.npz")


def test_log_with_mismatched_lengths(controller):
    log = synthetic_log(controller)
    with pytest.raises(NapasError, match="mismatched lengths"):
        ClosedLoopLog(log.t, log.ref, log.q[:-5], log.q_cm, log.f_fb, log.f_ff, log.meta)


def test_single_log_is_held_out_against_itself(controller):
    log = synthetic_log(controller, seconds=3.0, noise=5e-9)
    r = diagnose(log)
    assert r.top_effect == "none"
    assert r.details["data"]["split"]["mode"] == "blocks"
    assert r.details["data"]["train_samples"] > r.details["data"]["heldout_samples"] > 0


def test_sim_predictor_file_is_the_learned_static_model(tmp_path, controller):
    from napas_gpt.testing import quick_predictor
    from napas_gpt.twin.plant import build_twin

    twin = build_twin(twin_config())
    path = quick_predictor(
        twin,
        tmp_path / "p.pt",
        step=0.01,
        repetitions=1,
        num_points=200,
        num_inducing=50,
        adam_steps=0,
    )
    log = synthetic_log(controller, seconds=2.5, noise=5e-9)  # a stage without disturbance
    r = diagnose(log, config={"sim": {"predictor": str(path)}})
    assert r.details["sim"]["static_model"] == str(path)
    # the sim carries a static z force the real stage lacks: a z gap, nothing in x, y
    assert r.details["gap_present_axes"] == ["z"] and r.top_effect != "none"


def test_mostly_nan_log_is_refused(controller):
    log = synthetic_log(controller)
    log.q[: int(0.6 * len(log))] = np.nan
    with pytest.raises(NapasError, match="> 50 %"):
        diagnose(log)


def test_log_at_another_rate_and_with_another_controller(controller):
    log = synthetic_log(controller)
    with pytest.raises(NapasError, match="gap.sim.fs"):
        diagnose(log, config={"sim": {"fs": 1000.0}})
    other = dict(log.meta)
    other["controller"] = {"bandwidth_hz": 15.0, "fs": 2000.0}
    log2 = ClosedLoopLog(log.t, log.ref, log.q, log.q_cm, log.f_fb, log.f_ff, other, "<other>")
    with pytest.raises(NapasError, match="another controller"):
        diagnose(log2, config={"sim": {"controller_mismatch": "error"}})


def test_gap_package_never_touches_twin_internals():
    for path in (ROOT / "napas_gpt" / "gap").glob("*.py"):
        text = path.read_text()
        assert not re.search(r"napas_gpt\.twin|from napas_gpt import twin", text), path
        assert "twin_ground_truth" not in text, path
    # and importing the package pulls in no twin module
    code = (
        "import sys; import napas_gpt.gap as g; "
        "print([m for m in sys.modules if m.startswith('napas_gpt.twin')])"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "[]", done.stdout + done.stderr


# ------------------------------------------------------------------------- the script
def test_diagnose_script(tmp_path, controller):
    save_log(synthetic_log(controller, seconds=2.5, noise=5e-9, seed=1), tmp_path / "real.npz")
    save_log(synthetic_log(controller, seconds=2.5, noise=5e-9, seed=2), tmp_path / "held.npz")
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        str(ROOT / "scripts" / "diagnose.py"),
        f"real={tmp_path / 'real.npz'}",
        f"heldout={tmp_path / 'held.npz'}",
        f"hydra.run.dir={out}",
        "gap.localize.space_bin=0.004",  # a CLI override reaches diagnose
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "top effect: none" in done.stdout  # rigid body + noise: no gap
    # progress on stderr: a start and an end line for each of the five stages
    assert (
        done.stderr.count("diagnose [") == 10 and "diagnose [5/5] discrepancy model" in done.stderr
    )
    data = json.loads((out / "gap_report.json").read_text())
    assert data["top_effect"] == "none" and data["data"]["split"]["mode"] == "second log"
    assert data["localization"]["by_space"]["bin_size"] == 0.004
    for name in ("gap_report.md", "gap_time.png", "gap_spectrum.png", "gap_xy_map.png"):
        assert (out / name).exists()


def test_diagnose_script_without_real_is_a_one_line_error(tmp_path):
    cmd = [sys.executable, str(ROOT / "scripts" / "diagnose.py"), f"hydra.run.dir={tmp_path}"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode != 0
    assert "real" in done.stderr and "Traceback" not in done.stderr


@pytest.mark.filterwarnings("ignore:replay.*did not contract:RuntimeWarning")
def test_a_fit_that_makes_the_resimulated_gap_run_away_names_no_effect(bench, monkeypatch):
    """The magnet ripple withheld on a back-and-forth line of one pitch (27 mm): the ripple
    cannot be told from the map there, and a z gain error of about -92 % fits what the
    integrator holds (through f_fb), with an offset of +85 N beside it. Re-simulated, that
    gap grew 80-fold (shrink -7711 %) and `gain_error` was named; now the attribution runs
    again without it on z."""

    def one_pitch_lines(quick):
        def line(y):
            points = np.array([[0.03, y], [0.057, y], [0.03, y]])
            return bench.xy_path(points, 0.02, 0.5, 10.0, 500.0, bench.TS, dwell=0.3,
                                 lead_in=0.3, lead_out=0.3)  # fmt: skip

        return line(0.05), line(0.07)

    monkeypatch.setattr(bench, "trajectories", one_pitch_lines)
    case = bench.make_case("magnet_pitch_ripple", seed=0)
    r = diagnose(case.train, case.heldout, static_model=case.learned)
    assert "gain_error" not in r.selected and r.shrink_pct > 0.0
    assert r.details["shrink"]["dropped_runaway"] == {"gain_error": ["z"]}
    step = [s for s in r.details["selection_steps"] if s.get("stage") == "re-simulation"]
    assert step and "the attribution ran again without it" in step[0]["reason"]
