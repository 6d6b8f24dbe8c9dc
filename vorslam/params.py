"""Declaring and validating configuration parameters.

Every module keeps its parameters in one small frozen dataclass whose fields are made
with :func:`param`: a default, a unit, a one-line meaning and the valid range. The
composed configuration (:mod:`vorslam.config`) dumps them as commented TOML and
validates every value against that range. The leaf packages ``segmentation`` and
``scanmatch`` import nothing of ``vorslam`` (docs/method.md section 4) and carry a copy of this
file as ``_params.py``; keep the three in step.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

UNIT = "unit"
DOC = "doc"
LOW = "min"
HIGH = "max"
CHOICES = "choices"


def param(
    default: Any,
    *,
    unit: str,
    doc: str,
    min: float | None = None,  # noqa: A002 - reads naturally at the call site
    max: float | None = None,  # noqa: A002
    choices: Sequence[str] | None = None,
) -> Any:
    """A dataclass field carrying its unit, meaning and valid range (inclusive bounds)."""
    metadata = {UNIT: unit, DOC: doc, LOW: min, HIGH: max, CHOICES: tuple(choices or ())}
    return dataclasses.field(default=default, metadata=metadata)


def _check_scalar(key: str, value: Any, default: Any, meta: dict) -> str | None:
    """The reason ``value`` is invalid for a field whose default is ``default``, or None."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            return f"expected true or false, got {value!r}"
        return None
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            return f"expected an integer, got {value!r}"
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"expected a number, got {value!r}"
        if not math.isfinite(float(value)):
            return f"expected a finite number, got {value!r}"
    elif isinstance(default, str):
        if not isinstance(value, str):
            return f"expected a string, got {value!r}"
        choices = meta.get(CHOICES) or ()
        if choices and value not in choices:
            return f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}"
        return None
    low, high = meta.get(LOW), meta.get(HIGH)
    if low is not None and value < low:
        return f"must be >= {low}, got {value!r}"
    if high is not None and value > high:
        return f"must be <= {high}, got {value!r}"
    return None


def invalid_reason(key: str, value: Any, field: dataclasses.Field) -> str | None:
    """Why ``value`` does not fit the declared field (type, range, choices), or None if it does."""
    default = field.default
    meta = dict(field.metadata)
    if isinstance(default, tuple):
        if not isinstance(value, (tuple, list)):
            return f"expected a list, got {value!r}"
        if len(default) and len(value) != len(default):
            return f"expected {len(default)} values, got {len(value)}"
        for item, item_default in zip(value, default or value, strict=False):
            reason = _check_scalar(key, item, item_default, meta)
            if reason:
                return reason
        return None
    return _check_scalar(key, value, default, meta)


def check_section(section: Any, name: str | None = None) -> None:
    """Raise ``ValueError`` naming ``name.key`` for the first field of ``section`` out of range."""
    prefix = f"{name}." if name else ""
    for field in dataclasses.fields(section):
        if field.default is dataclasses.MISSING:
            continue
        value = getattr(section, field.name)
        reason = invalid_reason(field.name, value, field)
        if reason:
            from vorslam.errors import ConfigError

            raise ConfigError(prefix + field.name, reason)


def coerce(value: Any, field: dataclasses.Field) -> Any:
    """Convert a TOML value to the field's Python type (ints to floats, lists to tuples)."""
    default = field.default
    if isinstance(default, tuple) and isinstance(value, list):
        if default and isinstance(default[0], float):
            return tuple(float(v) if isinstance(v, int) and not isinstance(v, bool) else v
                         for v in value)
        return tuple(value)
    if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value
