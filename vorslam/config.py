"""The composed configuration: one section per module, TOML in and out, named presets.

Each section is its module's own frozen dataclass of parameters (made with
:func:`vorslam.params.param`, so every value has a unit, a meaning and a valid range).
The named configuration ``paper`` holds the paper's values and switches off everything
beyond the paper; the default starts from the paper's values and departs from one only
where a study in this project measured a better value (said next to the parameter).

A TOML file may start from a preset with a top-level ``preset = "paper"`` line; command
lines add ``--set section.key=value`` overrides on top.
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
from pathlib import Path
from typing import Any

from scanmatch import ICPConfig
from segmentation import SegmentationConfig
from vorslam.alignment import AlignmentConfig
from vorslam.association.check import ShapeCheckConfig
from vorslam.association.config import AssociationConfig
from vorslam.backend.config import BackendConfig
from vorslam.ekf import EKFConfig
from vorslam.errors import ConfigError
from vorslam.fastslam.config import FastSLAMConfig
from vorslam.io.output import OutputConfig
from vorslam.loops import LoopConfig
from vorslam.odometry import LaserOdometryConfig
from vorslam.params import CHOICES, DOC, HIGH, LOW, UNIT, check_section, coerce, invalid_reason
from vorslam.pipeline import PipelineConfig
from vorslam.refinement import RefineConfig
from vorslam.tracking import TrackingConfig
from vorslam.voronoi import LocalMapConfig

PRESETS = ("default", "paper")


@dataclasses.dataclass(frozen=True)
class Config:
    """The whole VorSLAM configuration: one attribute per module section."""

    pipeline: PipelineConfig = dataclasses.field(default_factory=PipelineConfig)
    segmentation: SegmentationConfig = dataclasses.field(default_factory=SegmentationConfig)
    ekf: EKFConfig = dataclasses.field(default_factory=EKFConfig)
    association: AssociationConfig = dataclasses.field(default_factory=AssociationConfig)
    shape: ShapeCheckConfig = dataclasses.field(default_factory=ShapeCheckConfig)
    local_maps: LocalMapConfig = dataclasses.field(default_factory=LocalMapConfig)
    refine: RefineConfig = dataclasses.field(default_factory=RefineConfig)
    scanmatch: ICPConfig = dataclasses.field(default_factory=ICPConfig)
    odometry: LaserOdometryConfig = dataclasses.field(default_factory=LaserOdometryConfig)
    loops: LoopConfig = dataclasses.field(default_factory=LoopConfig)
    backend: BackendConfig = dataclasses.field(default_factory=BackendConfig)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    alignment: AlignmentConfig = dataclasses.field(default_factory=AlignmentConfig)
    fastslam: FastSLAMConfig = dataclasses.field(default_factory=FastSLAMConfig)
    output: OutputConfig = dataclasses.field(default_factory=OutputConfig)

    def __post_init__(self) -> None:
        for name, _ in CONFIG_SECTIONS:
            check_section(getattr(self, name), name)


# (name, section class) in the order of docs/method.md section 3; the TOML dump follows it.
CONFIG_SECTIONS: tuple[tuple[str, type], ...] = tuple(
    (f.name, f.default_factory) for f in dataclasses.fields(Config)  # type: ignore[misc]
)


def _section_classes() -> dict[str, type]:
    return dict(CONFIG_SECTIONS)


def paper_overrides() -> dict[str, Any]:
    """The ``paper`` preset as ``{"section.key": value}`` overrides of the default."""
    overrides: dict[str, Any] = {}
    for name, cls in CONFIG_SECTIONS:
        for key, value in getattr(cls, "PAPER", {}).items():
            overrides[f"{name}.{key}"] = value
    return overrides


def _did_you_mean(word: str, choices) -> str:
    """``" (did you mean 'x'?)"`` for the choice nearest to ``word`` (difflib), or ``""``."""
    # Separators and case ignored, so "vsmax" finds "vs_max".
    def squash(text: str) -> str:
        return text.replace("_", "").replace("-", "").lower()

    choices = list(choices)
    by_squashed = {squash(c): c for c in choices}
    exact = by_squashed.get(squash(word))
    if exact is not None:
        return f" (did you mean '{exact}'?)"
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _field_of(key: str) -> tuple[str, str, dataclasses.Field]:
    if "." not in key:
        raise ConfigError(key, "expected section.key (see 'vorslam config --dump')")
    section_name, _, name = key.partition(".")
    classes = _section_classes()
    if section_name not in classes:
        raise ConfigError(key, f"unknown section '{section_name}'"
                          f"{_did_you_mean(section_name, classes)}; sections: "
                          + ", ".join(classes))
    fields = {f.name: f for f in dataclasses.fields(classes[section_name])}
    if name not in fields:
        every = [f"{s}.{f.name}" for s, c in classes.items() for f in dataclasses.fields(c)]
        raise ConfigError(key, f"unknown key in section [{section_name}]"
                          f"{_did_you_mean(key, every)}")
    return section_name, name, fields[name]


def with_overrides(config: Config, overrides: dict[str, Any]) -> Config:
    """A copy of ``config`` with ``{"section.key": value}`` overrides applied and validated."""
    per_section: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        section_name, name, field = _field_of(key)
        value = coerce(value, field)
        reason = invalid_reason(name, value, field)
        if reason:
            raise ConfigError(key, reason)
        per_section.setdefault(section_name, {})[name] = value
    try:
        changes = {
            name: dataclasses.replace(getattr(config, name), **values)
            for name, values in per_section.items()
        }
        return dataclasses.replace(config, **changes)
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:  # a section's own cross-field check
        raise ConfigError(", ".join(overrides) or "config", str(error)) from error


def preset(name: str) -> Config:
    """The named configuration ``default`` or ``paper``."""
    if name == "default":
        return Config()
    if name == "paper":
        return with_overrides(Config(), paper_overrides())
    raise ConfigError("preset", f"unknown preset {name!r}; presets: {', '.join(PRESETS)}")


def _flatten(table: dict[str, Any], source: str) -> tuple[str | None, dict[str, Any]]:
    base = table.pop("preset", None)
    if base is not None and not isinstance(base, str):
        raise ConfigError("preset", f"{source}: expected a preset name string")
    flat: dict[str, Any] = {}
    for section_name, values in table.items():
        if not isinstance(values, dict):
            raise ConfigError(section_name, f"{source}: expected a [{section_name}] table")
        for key, value in values.items():
            flat[f"{section_name}.{key}"] = value
    return base, flat


def load_config(path: str | Path) -> Config:
    """Read a configuration from a TOML file (absent keys keep their preset/default values)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError("config", f"cannot read {path}: {error.strerror or error}") from error
    except UnicodeDecodeError as error:
        line = path.read_bytes()[:error.start].count(b"\n") + 1
        raise ConfigError("config", f"{path}:{line}: not UTF-8 text (byte "
                                    f"0x{error.object[error.start]:02x}); a configuration "
                                    "is a TOML text file") from None
    return config_from_toml(text, str(path))


def config_from_toml(text: str, source: str = "<text>") -> Config:
    """A configuration from TOML text (e.g. the one stored in a saved state)."""
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError("config", f"{source}: not valid TOML: {error}") from error
    base, flat = _flatten(table, source)
    return with_overrides(preset(base or "default"), flat)


def parse_set(assignment: str) -> tuple[str, Any]:
    """Parse one ``section.key=value`` override; the value is TOML, or else a bare string."""
    key, sep, text = assignment.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(assignment, "expected section.key=value")
    text = text.strip()
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text
    return key, value


def resolve_config(spec: str | Path | None = None, sets: list[str] | None = None) -> Config:
    """The configuration a command uses: a preset name or TOML file, then ``--set`` overrides."""
    if spec is None or str(spec) in PRESETS:
        config = preset(str(spec) if spec is not None else "default")
    else:
        config = load_config(spec)
    if sets:
        config = with_overrides(config, dict(parse_set(s) for s in sets))
    return config


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def dump_config(config: Config, comments: bool = True) -> str:
    """The configuration as TOML that :func:`load_config` reads back unchanged."""
    lines: list[str] = []
    if comments:
        lines += ["# VorSLAM configuration. Every key: default, unit and meaning.",
                  "# Load with --config FILE; override single keys with --set section.key=value.",
                  ""]
    for name, _ in CONFIG_SECTIONS:
        section = getattr(config, name)
        if comments and section.__doc__:
            lines.append(f"# {section.__doc__.strip().splitlines()[0]}")
        lines.append(f"[{name}]")
        for field in dataclasses.fields(section):
            value = getattr(section, field.name)
            if comments:
                meta = field.metadata
                note = meta.get(DOC, "")
                unit = meta.get(UNIT, "")
                bounds = []
                low, high = meta.get(LOW), meta.get(HIGH)
                if low is not None and high is not None:
                    bounds.append(f"range [{low}, {high}]")
                elif low is not None:
                    bounds.append(f">= {low}")
                elif high is not None:
                    bounds.append(f"<= {high}")
                if meta.get(CHOICES):
                    bounds.append("one of " + ", ".join(meta[CHOICES]))
                default = field.default
                extra = [f"unit: {unit}" if unit else "unit: -"] + bounds
                if value != default:
                    extra.append(f"default {_toml_value(default)}")
                lines.append(f"# {note} ({'; '.join(extra)})")
            lines.append(f"{field.name} = {_toml_value(value)}")
        lines.append("")
    return "\n".join(lines)


def config_to_dict(config: Config) -> dict[str, dict[str, Any]]:
    """The configuration as nested plain dicts (for JSON summaries)."""
    return {name: dataclasses.asdict(getattr(config, name)) for name, _ in CONFIG_SECTIONS}
