"""One declarative schema for the tables of a task file.

Each table is a frozen dataclass whose fields carry their documentation and their constraints
(``setting(default, doc, gt=0, ...)``). ``build`` is the one validator: it checks every key of a
TOML table against the dataclass (unknown keys, type, finiteness, range, choices, list shapes) and
raises ``ConfigError`` with one line that names the field and says what to write instead.
``docs_table`` renders the same fields as the Markdown table of docs/TASKS.md, so fields,
defaults, validation and the docs come from one place.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any

INT64_MAX = 2**63 - 1
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")  # a task or run name is also a folder name


class ConfigError(ValueError):
    """A task value is invalid; the message names the field and the fix."""


def setting(default: Any, doc: str, *, gt: float | None = None, ge: float | None = None,
            lt: float | None = None, le: float | None = None, choices: tuple[str, ...] | None = None,
            length: int | None = None) -> Any:
    """A dataclass field with its documentation and constraints (numbers: ``gt``/``ge``/``lt``/``le``;
    strings: ``choices``; tuples of ints: ``length`` and the bounds for every item)."""
    return dataclasses.field(default=default, metadata={
        "doc": doc, "gt": gt, "ge": ge, "lt": lt, "le": le, "choices": choices, "length": length})


def _range_text(meta: dict[str, Any]) -> str:
    bounds = {op: meta.get(key) for op, key in ((">", "gt"), (">=", "ge"), ("<", "lt"), ("<=", "le"))}
    if bounds == {">": 0, ">=": None, "<": None, "<=": None}:
        return "positive"
    return " and ".join(f"{op} {value:g}" for op, value in bounds.items() if value is not None)


def _type_name(default: Any) -> str:
    if isinstance(default, bool):
        return "true or false"
    if isinstance(default, int):
        return "a whole number"
    if isinstance(default, float):
        return "a number"
    if isinstance(default, tuple):
        return "a list of whole numbers"
    return "a string"


def check_name(value: Any, where: str) -> str:
    """A task or run name: 1-128 letters, digits, '.', '_' or '-', starting with a letter or digit
    (it names a folder in the store, so no '/', no '..', no spaces)."""
    if not isinstance(value, str) or not NAME_PATTERN.fullmatch(value) or ".." in value:
        shown = repr(value) if not isinstance(value, str) or len(value) <= 40 else repr(value[:40] + "...")
        raise ConfigError(f"{where}: {shown} is not a valid name; use 1-128 letters, digits, '.', '_' or '-', "
                          "starting with a letter or digit, e.g. nine-rooms")
    return value


def check_number(value: Any, where: str, meta: dict[str, Any], whole: bool) -> float | int:
    """A finite number (a whole one if ``whole``) inside the field's bounds; else ``ConfigError``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: must be {'a whole number' if whole else 'a number'} (got {value!r})")
    if whole and not isinstance(value, int):
        raise ConfigError(f"{where}: must be a whole number (got {value!r})")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}: must be a finite number (got {value!r})")
    if isinstance(value, int) and abs(value) > INT64_MAX:
        raise ConfigError(f"{where}: {value} is too large; use a value below 2**63")
    bad = ((meta.get("gt") is not None and not value > meta["gt"])
           or (meta.get("ge") is not None and not value >= meta["ge"])
           or (meta.get("lt") is not None and not value < meta["lt"])
           or (meta.get("le") is not None and not value <= meta["le"]))
    if bad:
        raise ConfigError(f"{where}: must be {_range_text(meta)} (got {value!r})")
    return value


def check_value(value: Any, default: Any, where: str, meta: dict[str, Any]) -> Any:
    """``value`` checked against the type of ``default`` and the constraints in ``meta``."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: must be true or false (got {value!r})")
        return value
    if isinstance(default, (int, float)):
        # kept as written (an int stays an int): the value is part of the jobs' identities
        return check_number(value, where, meta, whole=isinstance(default, int))
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{where}: must be a string (got {value!r})")
        if meta.get("choices") and value not in meta["choices"]:
            raise ConfigError(f"{where}: unknown value {value!r}; choose one of "
                              + ", ".join(f'"{c}"' for c in meta["choices"]))
        return value
    if isinstance(default, tuple):
        n = meta.get("length")
        if not isinstance(value, list) or not value or (n is not None and len(value) != n):
            shape = f"{n} whole numbers" if n else "a non-empty list of whole numbers"
            raise ConfigError(f"{where}: must be {shape}, e.g. {list(default)} (got {value!r})")
        return tuple(check_number(v, f"{where}[{i}]", meta, whole=True) for i, v in enumerate(value))
    raise TypeError(f"no rule for a setting of type {type(default).__name__}")  # a schema bug, not user input


def as_table(table: Any, where: str) -> dict[str, Any]:
    """``table`` if it is a TOML table; else ``ConfigError`` (``where``: its prefix, e.g. ``"env."``)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where.rstrip('.') or 'task'}: must be a table (got {table!r})")
    return table


def check_keys(table: Any, where: str, allowed: set[str] | list[str]) -> dict[str, Any]:
    """``table`` as a dict whose keys are all in ``allowed``; else ``ConfigError`` naming the first stranger."""
    as_table(table, where)
    unknown = sorted(set(table) - set(allowed), key=str)
    if unknown:
        key = unknown[0] if re.fullmatch(r"[A-Za-z0-9_-]{1,64}", unknown[0]) else repr(unknown[0])[:66]
        raise ConfigError(f"{where}{key}: unknown key; allowed keys here are {', '.join(sorted(allowed))}")
    return table


def build(cls: type, table: Any, where: str) -> Any:
    """An instance of the dataclass ``cls`` from a TOML table, every value validated.

    ``where`` is the table's prefix in error messages (``"learner."``). After the per-field checks,
    a ``check()`` method of ``cls`` (if any) validates rules that join several fields.
    """
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    check_keys(table, where, set(fields))
    values = {key: check_value(value, fields[key].default, f"{where}{key}", dict(fields[key].metadata))
              for key, value in table.items()}
    obj = cls(**values)
    if hasattr(obj, "check"):
        message = obj.check()
        if message:
            raise ConfigError(f"{where}{message}")
    return obj


def docs_table(cls: type, prefix: str = "") -> str:
    """The Markdown table of docs/TASKS.md for the dataclass ``cls``: key, type, default, meaning."""
    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for f in dataclasses.fields(cls):
        meta = dict(f.metadata)
        if "doc" not in meta:
            continue
        kind = _type_name(f.default)
        bounds = _range_text(meta)
        if meta.get("choices"):
            kind = " or ".join(f'`"{c}"`' for c in meta["choices"])
        elif bounds:
            kind += f", {bounds}"
        default = (str(f.default).lower() if isinstance(f.default, bool) else
                   f'"{f.default}"' if isinstance(f.default, str) else
                   str(list(f.default)) if isinstance(f.default, tuple) else repr(f.default))
        lines.append(f"| `{prefix}{f.name}` | {kind} | `{default}` | {meta['doc']} |")
    return "\n".join(lines)


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for error messages (a 10,000-item list stays one short line;
    ``repr`` also escapes newlines, so a message stays on one line)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."
