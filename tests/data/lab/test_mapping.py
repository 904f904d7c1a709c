"""The data/log_mapping and data/grid_mapping groups: one source of defaults (the structured
configs), YAML files Hydra composes the same way the importer does, units, and bad mappings."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from napas_gpt.data.lab.mapping import (
    GridMappingConfig,
    LogMappingConfig,
    mapping_names,
    resolve_mapping,
)
from napas_gpt.errors import NapasError

ROOT = Path(__file__).resolve().parents[3]
CONF = ROOT / "conf"


def _hydra(kind: str, name: str):
    """The mapping as Hydra composes it when a config selects it from the group."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="import_data", overrides=[f"+data/{kind}_mapping={name}"])
    return cfg.data[f"{kind}_mapping"]


@pytest.mark.parametrize("kind", ["log", "grid"])
def test_every_yaml_composes_in_hydra_as_the_importer_reads_it(kind):
    names = mapping_names(kind)
    assert "canonical" in names
    for name in names:
        ours = resolve_mapping(name, kind).config(kind)
        theirs = OmegaConf.to_object(_hydra(kind, name))
        assert ours == theirs, name


def test_canonical_yaml_is_the_structured_default():
    assert resolve_mapping("canonical", "log").config("log") == LogMappingConfig()
    assert resolve_mapping("canonical", "grid").config("grid") == GridMappingConfig()
    assert resolve_mapping(None).kind is None  # either kind, decided by the file
    for path in (CONF / "data").glob("*_mapping/canonical.yaml"):
        body = OmegaConf.load(path)
        assert list(body) == ["defaults"], path  # one source of defaults: the dataclasses


def test_mapping_extends_another():
    arr = resolve_mapping("simulink_array_example", "log").config("log")
    base = resolve_mapping("simulink_example", "log").config("log")
    assert arr.t.source == "tout" and arr.q_cm.source == "cm_pose"
    assert arr.q == base.q and arr.f_ff.columns == [7, 8, 9, 10, 11, 12]
    assert resolve_mapping("simulink_example").kind == "log"  # from its group
    assert resolve_mapping("lab_example").kind == "grid"


def test_mapping_from_a_path_and_a_dict(tmp_path):
    p = tmp_path / "mylab.yaml"
    p.write_text(
        "defaults:\n  - base_log_mapping\n  - _self_\nq:\n  source: pos\n  unit: [um, urad]\n"
    )
    m = resolve_mapping(str(p))
    assert m.kind == "log" and m.name == "mylab" and m.config("log").q.unit == ["um", "urad"]
    d = resolve_mapping({"q": {"source": "pos"}}, "log").config("log")
    assert d.q.source == "pos" and d.ref.source == "ref"
    with pytest.raises(NapasError, match="is a log mapping, not a grid mapping"):
        resolve_mapping(str(p), "grid")


@pytest.mark.parametrize(
    ("body", "expect"),
    [
        (
            "q:\n  colums: [1]\n",
            r"bad mapping entry 'q.colums': Key 'colums' not in 'SignalMapping'",
        ),
        ("qq:\n  source: x\n", r"bad mapping entry 'qq'"),
        ("q:\n  columns: one\n", r"bad mapping entry 'q.columns'"),
        ("q: [\n", r"not a valid YAML mapping"),
    ],
)
def test_bad_mapping_file_is_one_line(tmp_path, body, expect):
    p = tmp_path / "bad.yaml"
    p.write_text("defaults:\n  - base_log_mapping\n  - _self_\n" + body)
    with pytest.raises(NapasError, match=expect) as err:
        resolve_mapping(str(p))
    assert "\n" not in str(err.value) and str(p) in str(err.value)


def test_unknown_names():
    with pytest.raises(
        NapasError, match=r"mapping 'nope': no conf/data/log_mapping/nope.yaml \(known: canonical"
    ):
        resolve_mapping("nope", "log")
    with pytest.raises(NapasError, match="it is a grid mapping"):
        resolve_mapping("lab_example", "log")
    p = Path("/nonexistent/x.yaml")
    with pytest.raises(NapasError, match="file not found"):
        resolve_mapping(str(p))


@pytest.mark.parametrize("name", ["simulink_example", "dspace_example"])
def test_readme_worked_mappings_are_the_shipped_ones(tmp_path, name):
    """README "Your own data" shows each example mapping; it must not drift from the file."""
    readme = (ROOT / "README.md").read_text()
    head = f"`conf/data/log_mapping/{name}.yaml`:\n```yaml\n"
    assert head in readme
    block = readme.split(head, 1)[1].split("```", 1)[0]
    p = tmp_path / f"{name}_readme.yaml"
    p.write_text(block)
    shown = resolve_mapping(str(p), "log").config("log")
    shipped = resolve_mapping(name, "log").config("log")
    shown.description = shipped.description
    assert shown == shipped
