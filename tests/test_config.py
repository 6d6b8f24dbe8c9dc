"""Configuration: TOML round trip, presets, overrides and the errors that name the key."""

from __future__ import annotations

import dataclasses
import tomllib

import pytest

from vorslam.cli.main import main
from vorslam.config import (
    CONFIG_SECTIONS,
    Config,
    dump_config,
    load_config,
    paper_overrides,
    parse_set,
    preset,
    resolve_config,
    with_overrides,
)
from vorslam.errors import ConfigError
from vorslam.params import DOC, UNIT


def test_every_parameter_has_unit_and_meaning() -> None:
    for name, cls in CONFIG_SECTIONS:
        for field in dataclasses.fields(cls):
            assert UNIT in field.metadata, f"{name}.{field.name} has no unit"
            assert field.metadata.get(DOC), f"{name}.{field.name} has no meaning"


def test_dump_round_trips(tmp_path) -> None:
    config = with_overrides(Config(), {"ekf.q_xy": 0.02, "ekf.motion_model": "constant"})
    path = tmp_path / "c.toml"
    path.write_text(dump_config(config))
    assert load_config(path) == config
    assert load_config(path) != Config()


def test_dump_lists_every_key_with_comment() -> None:
    text = dump_config(Config())
    table = tomllib.loads(text)
    for name, cls in CONFIG_SECTIONS:
        assert set(table[name]) == {f.name for f in dataclasses.fields(cls)}
    assert "# constant model: std of the x and y odometry increment per step (unit: m" in text


def test_paper_preset_differs_where_the_paper_does() -> None:
    paper = preset("paper")
    for key, value in paper_overrides().items():
        section, _, name = key.partition(".")
        assert getattr(getattr(paper, section), name) == value
    assert paper.ekf.motion_model == "constant"


def test_file_may_start_from_a_preset(tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('preset = "paper"\n[ekf]\nq_xy = 0.05\n')
    config = load_config(path)
    assert config.ekf.motion_model == "constant" and config.ekf.q_xy == 0.05


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("ekf.q_xy=-1", "ekf.q_xy"),
        ("ekf.nope=1", "ekf.nope"),
        ("nosection.key=1", "nosection"),
        ("ekf.motion_model=sideways", "ekf.motion_model"),
        ("ekf.initial_capacity=2.5", "ekf.initial_capacity"),
        ("ekf.gate_probability=true", "ekf.gate_probability"),
        ("justakey", "justakey"),
        # a section's own cross-field check (min below max) is a configuration error too
        ("segmentation.corner_min_angle=2.5", "corner_min_angle"),
    ],
)
def test_bad_overrides_name_the_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        resolve_config(None, [override])


def test_set_values_are_toml_or_bare_strings() -> None:
    assert parse_set("ekf.q_xy=0.5") == ("ekf.q_xy", 0.5)
    assert parse_set("ekf.motion_model=constant") == ("ekf.motion_model", "constant")
    assert parse_set("a.b = true") == ("a.b", True)
    config = resolve_config(None, ["ekf.q_xy=1"])  # an int where a float is declared
    assert config.ekf.q_xy == 1.0 and isinstance(config.ekf.q_xy, float)


def test_bad_file_errors_name_the_file(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[ekf\n")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_config(path)
    path.write_text("[ekf]\nq_xy = 'x'\n")
    with pytest.raises(ConfigError, match=r"ekf\.q_xy"):
        load_config(path)
    with pytest.raises(ConfigError, match="missing.toml"):
        load_config(tmp_path / "missing.toml")


def test_cli_dump_is_loadable(tmp_path, capsys) -> None:
    assert main(["config", "--dump", "--set", "ekf.q_xy=0.03"]) == 0
    text = capsys.readouterr().out
    path = tmp_path / "dumped.toml"
    path.write_text(text)
    assert load_config(path).ekf.q_xy == 0.03


def test_cli_reports_bad_key_on_stderr(capsys) -> None:
    assert main(["config", "--set", "ekf.bogus=1"]) != 0
    err = capsys.readouterr().err
    assert "ekf.bogus" in err


def test_every_dataset_configuration_loads_and_changes_something() -> None:
    """``data/configs``: per-dataset files the README's rows name; each must load and
    differ from the default (else it would be a row of the default configuration)."""
    from pathlib import Path

    from vorslam.config import Config, dump_config, load_config

    files = sorted((Path(__file__).resolve().parents[1] / "data" / "configs").glob("*.toml"))
    assert files
    default = dump_config(Config())
    for path in files:
        assert dump_config(load_config(path)) != default, path
