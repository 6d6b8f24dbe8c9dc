"""Reading a batch plan (TOML) and expanding it into jobs (the format is documented in
:mod:`vorslam.batch`).

A plan is expanded without running anything: every job's configuration is built once here,
so a wrong key, a value out of range or an oracle run on a real log is reported before the
first job starts (``vorslam batch --dry-run`` stops there).
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from vorslam.errors import ConfigError, VorSLAMError
from vorslam.methods import METHODS

SIMS_DIR = "sims"
"""Sub-folder of the batch folder holding the shared simulations, one folder per key."""

_LOG_OPTION_KEYS = ("lenient", "time_from_index", "laser_pose", "max_range", "scan_topic",
                    "odom_topic", "wheel_radius", "half_axle", "ticks_per_degree")
_TOP_KEYS = {"name", "config", "methods", "stop_after", "set", "grid", "variants", "simulate",
             "logs"}
_SIM_KEYS = {"world", "seeds", "seed", "noise", "steps", "name", "truth"}
_LOG_KEYS = {"path", "name", "relations", "reference", "max_dt"} | set(_LOG_OPTION_KEYS)
_UNSAFE = re.compile(r"[^A-Za-z0-9._=+-]+")


class PlanError(VorSLAMError, ValueError):
    """A batch plan is malformed: names the plan file, the key and what was expected."""

    def __init__(self, path: str | Path, key: str, reason: str) -> None:
        self.path = str(path)
        self.key = key
        self.reason = reason
        super().__init__(f"{self.path}: {key}: {reason}")


@dataclass(frozen=True)
class SimSpec:
    """One simulation shared by the jobs that use it.

    Attributes:
        key: its folder name under ``DIR/sims`` (world, seed, noise, steps).
        world: a world name of ``data/worlds`` or the absolute path of a ``.geojson`` file.
        seed: the seed of the simulator's random generator.
        noise: the odometry-noise profile (``default``, ``paper``, ``none``, ``SX,SY,STH_DEG``).
        steps: number of scans, or None for the path's laps.
        sim_dir: the absolute folder the simulation is written to.
    """

    key: str
    world: str
    seed: int
    noise: str
    steps: int | None
    sim_dir: str


@dataclass(frozen=True)
class Job:
    """One run of a plan: (simulate) + run + evaluate, written into ``out_dir``.

    Plain data only, so it pickles to any Dask worker and reads back from ``job.json``.

    Attributes:
        id: the job's folder name, readable and stable (made from its parameters).
        input: the input's name (world name or log name).
        method: ``pipeline.method`` of the run, or None for the configuration's.
        config: the base configuration: a preset name or an absolute TOML path (None =
            default).
        overrides: ``(("section.key", value), ...)`` applied on top of ``config``, in order:
            the plan's ``set``, the variant, the grid point, the method.
        params: the grid point ``(("section.key", value), ...)`` (the table's columns).
        variant: the name of the plan variant, or None.
        sim: the simulation the job runs on, or None for a log input.
        log: the absolute log path of a log input (the simulation's ``log.clf`` otherwise).
        log_options: :class:`vorslam.io.options.LogOptions` fields for a log input.
        stop_after: process only the first N scans, or None.
        truth: evaluate against the simulation's truth.
        relations: a Kümmerle relations file to evaluate against, or None.
        reference: a reference trajectory to evaluate against, or None.
        max_dt: largest timestamp difference (s) when matching relations / reference poses.
        out_dir: the absolute folder of the job's results.
    """

    id: str
    input: str
    method: str | None
    config: str | None
    overrides: tuple[tuple[str, Any], ...]
    params: tuple[tuple[str, Any], ...]
    variant: str | None
    sim: SimSpec | None
    log: str | None
    log_options: tuple[tuple[str, Any], ...]
    stop_after: int | None
    truth: bool
    relations: str | None
    reference: str | None
    max_dt: float
    out_dir: str

    @property
    def log_path(self) -> str:
        """The log the run reads: the input log, or the simulation's ``log.clf``."""
        if self.sim is not None:
            return str(Path(self.sim.sim_dir) / "log.clf")
        assert self.log is not None
        return self.log

    def as_dict(self) -> dict[str, Any]:
        """Plain-JSON form (what ``job.json`` holds under ``job``)."""
        out = asdict(self)
        out["overrides"] = dict(self.overrides)
        out["params"] = dict(self.params)
        out["log_options"] = dict(self.log_options)
        return out


@dataclass
class Plan:
    """A plan expanded into jobs.

    Attributes:
        path: the plan file.
        name: the plan's name (default: the file stem).
        out_dir: the batch folder.
        jobs: every job, in plan order (inputs, then methods, then variants, then grid).
        sims: the simulations the jobs share, by key.
        grid_keys: the grid's ``section.key`` names, in plan order (table columns).
    """

    path: Path
    name: str
    out_dir: Path
    jobs: list[Job] = field(default_factory=list)
    sims: dict[str, SimSpec] = field(default_factory=dict)
    grid_keys: list[str] = field(default_factory=list)


def value_text(value: Any) -> str:
    """A parameter value as it appears in a job id: short, stable, filename-safe."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, float):
        text = format(value, ".6g") if math.isfinite(value) else str(value)
    else:
        text = str(value)
    return _UNSAFE.sub("_", text).strip("_") or "_"


def _short_names(keys: list[str]) -> dict[str, str]:
    """``section.key`` -> ``key`` where the last part is unique among ``keys``."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return {k: (s if last.count(s) == 1 else k) for k, s in zip(keys, last, strict=True)}


def _seeds(path: Path, where: str, entry: dict[str, Any]) -> list[int]:
    if "seed" in entry and "seeds" in entry:
        raise PlanError(path, where, "give either 'seed' or 'seeds', not both")
    spec = entry.get("seeds", entry.get("seed", 0))
    if isinstance(spec, bool):
        raise PlanError(path, f"{where}.seeds", "expected integers")
    if isinstance(spec, int):
        return [spec]
    if isinstance(spec, list):
        if not spec or not all(isinstance(s, int) and not isinstance(s, bool) for s in spec):
            raise PlanError(path, f"{where}.seeds", f"expected a non-empty list of integers, "
                                                    f"got {spec!r}")
        if len(set(spec)) != len(spec):
            raise PlanError(path, f"{where}.seeds", "a seed is listed twice")
        return list(spec)
    if isinstance(spec, dict):
        unknown = set(spec) - {"start", "count", "stop"}
        start = spec.get("start", 0)
        if unknown or not isinstance(start, int) or ("count" in spec) == ("stop" in spec):
            raise PlanError(path, f"{where}.seeds", "a range is {start = S, count = N} or "
                                                    "{start = S, stop = E} (E excluded)")
        stop = start + spec["count"] if "count" in spec else spec["stop"]
        if not isinstance(stop, int) or stop <= start:
            raise PlanError(path, f"{where}.seeds", "the range holds no seed")
        return list(range(start, stop))
    raise PlanError(path, f"{where}.seeds", f"expected an integer, a list or a range table, "
                                            f"got {spec!r}")


def _str_list(path: Path, key: str, value: Any, default: list[str]) -> list[str]:
    if value is None:
        return default
    if isinstance(value, str):
        return [value]
    if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        return list(value)
    raise PlanError(path, key, f"expected a string or a non-empty list of strings, got "
                               f"{value!r}")


def _overrides_table(path: Path, key: str, table: Any) -> dict[str, Any]:
    if table is None:
        return {}
    if not isinstance(table, dict):
        raise PlanError(path, key, "expected a table of \"section.key\" = value")
    flat: dict[str, Any] = {}
    for name, value in table.items():
        if isinstance(value, dict):  # [set.ekf] q_xy = ... is the same as "ekf.q_xy" = ...
            for sub, inner in _overrides_table(path, f"{key}.{name}", value).items():
                flat[f"{name}.{sub}"] = inner
        else:
            flat[name] = value
    return flat


def _resolve(base: Path, text: str) -> str:
    path = Path(text).expanduser()
    return str(path if path.is_absolute() else (base / path).resolve())


def _world(base: Path, path: Path, where: str, text: Any) -> tuple[str, str]:
    """The world's stored form (name or absolute path) and its display name."""
    from vorslam.sim.worlds import BUILDERS

    if not isinstance(text, str) or not text:
        raise PlanError(path, f"{where}.world", "expected a world name or a .geojson path")
    if text.endswith(".geojson") or "/" in text:
        resolved = _resolve(base, text)
        if not Path(resolved).is_file():
            raise PlanError(path, f"{where}.world", f"no world file {resolved}")
        return resolved, Path(resolved).stem
    if text not in BUILDERS:
        raise PlanError(path, f"{where}.world", f"unknown world {text!r}: one of "
                                                f"{', '.join(BUILDERS)} or a .geojson path")
    return text, text


def load_plan(path: str | Path, out_dir: str | Path) -> Plan:
    """Read a plan file and expand it into jobs writing under ``out_dir``.

    Relative paths in the plan (configuration file, worlds, logs, relations, references)
    are taken from the plan file's folder. Raises :class:`PlanError` (file, key, reason)
    for a malformed plan and :class:`vorslam.errors.ConfigError` for a configuration key or
    value that a job would reject.
    """
    path = Path(path)
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PlanError(path, "file", "no such plan file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise PlanError(path, "file", f"not valid TOML: {error}") from error
    return expand_plan(document, path, out_dir)


def expand_plan(document: dict[str, Any], path: str | Path, out_dir: str | Path) -> Plan:
    """Expand a parsed plan (the TOML document as a dict) into jobs; see :func:`load_plan`."""
    from vorslam.config import PRESETS, resolve_config, with_overrides

    path = Path(path)
    base = path.resolve().parent
    out = Path(out_dir).resolve()
    unknown = sorted(set(document) - _TOP_KEYS)
    if unknown:
        raise PlanError(path, unknown[0], f"unknown key; a plan has {', '.join(sorted(_TOP_KEYS))}")
    plan = Plan(path=path, name=str(document.get("name", path.stem)), out_dir=out)

    config_spec = document.get("config")
    if config_spec is not None:
        if not isinstance(config_spec, str):
            raise PlanError(path, "config", "expected a preset name or a TOML file path")
        if config_spec not in PRESETS:
            config_spec = _resolve(base, config_spec)
            if not Path(config_spec).is_file():
                raise PlanError(path, "config", f"no configuration file {config_spec}")
    base_config = resolve_config(config_spec)

    methods = _str_list(path, "methods", document.get("methods"), [])
    for method in methods:
        if method not in METHODS:
            raise PlanError(path, "methods", f"unknown method {method!r}: one of "
                                             f"{', '.join(METHODS)}")
    method_choices: list[str | None] = list(methods) or [None]

    stop_after = document.get("stop_after")
    if stop_after is not None and (not isinstance(stop_after, int) or stop_after < 1):
        raise PlanError(path, "stop_after", f"expected a positive integer, got {stop_after!r}")

    fixed = _overrides_table(path, "set", document.get("set"))
    grid = _overrides_table(path, "grid", document.get("grid"))
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise PlanError(path, f"grid.{key}", "expected a non-empty list of values")
    plan.grid_keys = list(grid)
    points = [tuple(zip(grid, combo, strict=True))
              for combo in itertools.product(*grid.values())] if grid else [()]

    # A variant: a name, optionally its own base configuration ("config", as the plan's)
    # and the methods it applies to ("methods"; default all), and "section.key" overrides.
    variants: list[tuple[str | None, dict[str, Any], Any, str | None, set[str] | None]] = []
    for k, entry in enumerate(document.get("variants", []) or []):
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            raise PlanError(path, f"variants[{k}]", "a variant is a table with a 'name' and "
                                                    "\"section.key\" = value entries")
        variant_spec = entry.get("config", config_spec)
        if variant_spec is not None and variant_spec != config_spec:
            if not isinstance(variant_spec, str):
                raise PlanError(path, f"variants[{k}].config",
                                "expected a preset name or a TOML file path")
            if variant_spec not in PRESETS:
                variant_spec = _resolve(base, variant_spec)
                if not Path(variant_spec).is_file():
                    raise PlanError(path, f"variants[{k}].config",
                                    f"no configuration file {variant_spec}")
        only = entry.get("methods")
        if only is not None:
            only = set(_str_list(path, f"variants[{k}].methods", only, []))
        settings = _overrides_table(path, f"variants[{k}]",
                                    {n: v for n, v in entry.items()
                                     if n not in ("name", "config", "methods")})
        variant_config = (base_config if variant_spec == config_spec
                          else resolve_config(variant_spec))
        variants.append((entry["name"], settings, variant_config, variant_spec, only))
    if len({v[0] for v in variants}) != len(variants):
        raise PlanError(path, "variants", "two variants have the same name")
    variants = variants or [(None, {}, base_config, config_spec, None)]

    inputs = _inputs(document, path, base, out, plan)
    if not inputs:
        raise PlanError(path, "simulate/logs", "the plan has no input: add [[simulate]] or "
                                               "[[logs]] entries")
    short = _short_names(plan.grid_keys)
    checked: dict[tuple, None] = {}
    ids: dict[str, int] = {}
    for item in inputs:
        for method in method_choices:
            if method == "oracle" and item["sim"] is None:
                raise PlanError(path, "methods", f"method 'oracle' needs simulator truth; "
                                                 f"input {item['name']!r} is a log")
            for variant, settings, variant_config, variant_spec, only in variants:
                if only is not None and method not in only:
                    continue
                for point in points:
                    overrides = dict(fixed)
                    overrides.update(settings)
                    overrides.update(point)
                    if method is not None:
                        overrides["pipeline.method"] = method
                    signature = (str(variant_spec),
                                 *((k, repr(v)) for k, v in overrides.items()))
                    if signature not in checked:
                        try:
                            with_overrides(variant_config, overrides)
                        except ConfigError as error:
                            raise ConfigError(error.key, f"{error.reason} (in plan "
                                                         f"{path})") from error
                        checked[signature] = None
                    parts = [item["prefix"]]
                    if method is not None:
                        parts.append(method)
                    if variant is not None:
                        parts.append(value_text(variant))
                    parts += [f"{value_text(short[k])}={value_text(v)}" for k, v in point]
                    job_id = "-".join(parts)
                    if job_id in ids:
                        raise PlanError(path, "inputs", f"two jobs would share the id "
                                                        f"{job_id!r}: give the inputs distinct "
                                                        "'name's")
                    ids[job_id] = len(plan.jobs)
                    plan.jobs.append(Job(
                        id=job_id, input=item["name"], method=method, config=variant_spec,
                        overrides=tuple(overrides.items()), params=tuple(point),
                        variant=variant, sim=item["sim"], log=item["log"],
                        log_options=item["log_options"], stop_after=stop_after,
                        truth=item["truth"], relations=item["relations"],
                        reference=item["reference"], max_dt=item["max_dt"],
                        out_dir=str(out / job_id)))
    return plan


def _inputs(document: dict[str, Any], path: Path, base: Path, out: Path,
            plan: Plan) -> list[dict[str, Any]]:
    """The plan's inputs, each as the fields its jobs share."""
    items: list[dict[str, Any]] = []
    simulate = document.get("simulate", []) or []
    if isinstance(simulate, dict):
        simulate = [simulate]
    for k, entry in enumerate(simulate):
        where = f"simulate[{k}]"
        if not isinstance(entry, dict):
            raise PlanError(path, where, "expected a table")
        unknown = sorted(set(entry) - _SIM_KEYS)
        if unknown:
            raise PlanError(path, f"{where}.{unknown[0]}", f"unknown key; a simulated input "
                                                           f"has {', '.join(sorted(_SIM_KEYS))}")
        world, world_name = _world(base, path, where, entry.get("world"))
        name = entry.get("name", world_name)
        if not isinstance(name, str) or not name:
            raise PlanError(path, f"{where}.name", "expected a non-empty string")
        noises = _str_list(path, f"{where}.noise", entry.get("noise"), ["default"])
        _check_noises(path, f"{where}.noise", noises)
        steps = entry.get("steps")
        if steps is not None and (not isinstance(steps, int) or steps < 1):
            raise PlanError(path, f"{where}.steps", f"expected a positive integer, got {steps!r}")
        truth = entry.get("truth", True)
        if not isinstance(truth, bool):
            raise PlanError(path, f"{where}.truth", "expected true or false")
        for seed in _seeds(path, where, entry):
            for noise in noises:
                key = "-".join([value_text(world_name), f"s{seed}", value_text(noise)]
                               + ([f"n{steps}"] if steps is not None else []))
                spec = SimSpec(key=key, world=world, seed=seed, noise=noise, steps=steps,
                               sim_dir=str(out / SIMS_DIR / key))
                if plan.sims.get(key, spec) != spec:
                    raise PlanError(path, where, f"two simulations would share the folder "
                                                 f"{key!r} (same world name, seed and noise "
                                                 "with different world files)")
                plan.sims[key] = spec
                items.append({
                    "name": name, "prefix": f"{value_text(name)}-s{seed}-{value_text(noise)}",
                    "sim": spec, "log": None, "log_options": (), "truth": truth,
                    "relations": None, "reference": None, "max_dt": 0.001})
    logs = document.get("logs", []) or []
    if isinstance(logs, dict):
        logs = [logs]
    for k, entry in enumerate(logs):
        where = f"logs[{k}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
            raise PlanError(path, where, "a log input is a table with a 'path'")
        unknown = sorted(set(entry) - _LOG_KEYS)
        if unknown:
            raise PlanError(path, f"{where}.{unknown[0]}", f"unknown key; a log input has "
                                                           f"{', '.join(sorted(_LOG_KEYS))}")
        # A missing log is not a plan error: that job fails and is reported, the rest run.
        log = _resolve(base, entry["path"])
        name = entry.get("name", Path(log).name.split(".")[0])
        if not isinstance(name, str) or not name:
            raise PlanError(path, f"{where}.name", "expected a non-empty string")
        options = tuple((key, tuple(entry[key]) if isinstance(entry[key], list) else entry[key])
                        for key in _LOG_OPTION_KEYS if key in entry)
        _check_log_options(path, where, options)
        files = {}
        for key in ("relations", "reference"):
            value = entry.get(key)
            if value is not None and not isinstance(value, str):
                raise PlanError(path, f"{where}.{key}", "expected a file path")
            files[key] = _resolve(base, value) if value else None
        max_dt = entry.get("max_dt", 0.001)
        if not isinstance(max_dt, (int, float)) or isinstance(max_dt, bool) or max_dt <= 0:
            raise PlanError(path, f"{where}.max_dt", "expected a positive number of seconds")
        items.append({"name": name, "prefix": value_text(name), "sim": None, "log": log,
                      "log_options": options, "truth": False, "max_dt": float(max_dt),
                      **files})
    return items


def _check_noises(path: Path, key: str, noises: list[str]) -> None:
    from vorslam.sim.motion import odometry_noise

    for noise in noises:
        try:
            odometry_noise(noise)
        except ConfigError as error:
            raise PlanError(path, key, error.reason) from error


def _check_log_options(path: Path, where: str, options: tuple[tuple[str, Any], ...]) -> None:
    from vorslam.io.options import LogOptions

    try:
        LogOptions(**dict(options))
    except TypeError as error:
        raise PlanError(path, where, f"log options: {error}") from error
