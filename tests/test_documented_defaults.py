"""The README's documented defaults are the configs' defaults (one source, no drift)."""

from __future__ import annotations

import re
from pathlib import Path

from hydra import compose, initialize_config_dir

from napas_gpt.config import register_all
from napas_gpt.constants import CONTROL_RATE_HZ, NAPAS_MASS

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _reproduce():
    register_all()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose(config_name="reproduce")


def _number(pattern: str) -> float:
    match = re.search(pattern, README)
    assert match, f"README no longer documents {pattern!r}"
    return float(match.group(1))


def test_readme_twin_defaults():
    cfg = _reproduce()
    assert _number(r"and ([\d.]+) N force measurement noise") == cfg.twin.sensors.force_noise
    assert _number(r"translator mass ([\d.]+) kg") == cfg.twin.mass == NAPAS_MASS
    pitch_mm = _number(r"magnet_pitch_ripple` \| periodic [^|]*pitch (\d+) mm")
    assert pitch_mm / 1e3 == cfg.twin.effects.magnet_pitch_ripple.pitch
    length_cm = _number(r"seeded, (\d+) cm correlation")
    assert length_cm / 1e2 == cfg.twin.effects.magnet_inconsistency.length


def test_readme_training_and_export_defaults():
    cfg = _reproduce()
    assert _number(r"`data\.n_train=(\d+)`") == cfg.data.n_train
    match = re.search(r"`train\.warm_start_points=\[(\d+),(\d+)\]`", README)
    assert match and [int(g) for g in match.groups()] == list(cfg.train.warm_start_points)
    assert _number(r"`model\.domain_margin` \(default ([\d.]+)\)") == cfg.model.domain_margin
    assert _number(r"default ([\d.]+) x the largest \|y\| in training") == cfg.model.clamp_factor


def test_readme_controller_defaults():
    cfg = _reproduce()
    assert _number(r"designed from the bandwidth \(([\d.]+) Hz by default\)") == (
        cfg.control.bandwidth_hz
    )
    assert _number(r"Tustin at (\d+) kHz") * 1e3 == cfg.control.fs == CONTROL_RATE_HZ
