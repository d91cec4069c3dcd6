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
import os
import re
from pathlib import Path
from typing import Any

INT64_MAX = 2**63 - 1
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")  # a task or run name is also a folder name
# Task texts are checked before tomllib sees them, which can take minutes and gigabytes over a hostile file.
# A size cap bounds its work (the shipped tasks are under 3 KiB) ...
MAX_TASK_BYTES = 256 * 1024
# ... but not alone: tomllib is quadratic in the parts of one dotted key (a.a.a...: 80 KB, 40,000 parts, 28 s
# and 6.4 GB). A task's keys are a few levels deep (env.layout.rows), so 64 parts is plenty.
MAX_KEY_PARTS = 64
_DOTTED = re.compile(r"(?<![A-Za-z0-9_-])(?:(?:[A-Za-z0-9_-]++|\"[^\"\n]*+\"|'[^'\n]*+')[ \t]*+\.[ \t]*+)"
                     rf"{{{MAX_KEY_PARTS}}}")  # possessive, and only from a key's start: linear in the text
GIB = 2**30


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
    # whole bounds as written (1000000, not 1e+06): the limit is what the message must say plainly
    return " and ".join(f"{op} {value if isinstance(value, int) else format(value, 'g')}"
                        for op, value in bounds.items() if value is not None)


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
    low = ((meta.get("gt") is not None and not value > meta["gt"])
           or (meta.get("ge") is not None and not value >= meta["ge"]))
    high = ((meta.get("lt") is not None and not value < meta["lt"])
            or (meta.get("le") is not None and not value <= meta["le"]))
    # a count below 1: "must be positive", as before counts had upper bounds (a sanity cap, beside the point here)
    if low and whole and meta.get("gt") == 0 and meta.get("ge") is None:
        raise ConfigError(f"{where}: must be positive (got {value!r})")
    if low or high:  # the whole range, so that a value above it reads the limit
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
        if not allowed:
            raise ConfigError(f"{where}{key}: unknown key; this table takes no keys, so remove it")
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


def check_task_size(nbytes: int, where: str, more: bool = False) -> None:
    """``ConfigError`` for a task text of more than ``MAX_TASK_BYTES`` (``where``: the file or ``--set``;
    ``more``: ``nbytes`` is only what was read of a stream, whose size is unknown)."""
    if nbytes > MAX_TASK_BYTES:
        size = f"more than {MAX_TASK_BYTES:,}" if more else f"{nbytes:,}"
        raise ConfigError(f"{where}: the task is {size} bytes; a task file may have at most {MAX_TASK_BYTES:,} "
                          f"bytes ({MAX_TASK_BYTES // 1024} KiB), shorten it")


def check_task_text(text: str, where: str) -> None:
    """``ConfigError`` for a task text that TOML would take too long to parse: too big, or with a dotted key
    of more than ``MAX_KEY_PARTS`` parts (``where``: the file or ``--set``). Run before ``tomllib``."""
    check_task_size(len(text.encode("utf-8", "surrogatepass")), where)
    deep = _DOTTED.search(text)
    if deep:
        line = text.count("\n", 0, deep.start()) + 1
        raise ConfigError(f"{where}: line {line}: a dotted key of more than {MAX_KEY_PARTS} parts "
                          f"({shown(deep.group(), 30)}); task keys are a few levels deep, e.g. env.layout.rows")


@dataclasses.dataclass(frozen=True)
class Need:
    """One big allocation a job makes: its size, and the setting that drives it (and its value)."""

    nbytes: float
    field: str
    value: Any


def need(nbytes: float, *factors: tuple[str, Any, float]) -> Need:
    """A ``Need`` of ``nbytes`` named after the factor furthest above its default; each factor is
    ``(field, value, value / default)``, so the message names the setting that was made absurd."""
    name, value, _ = max(factors, key=lambda f: f[2])
    return Need(float(nbytes), name, value)


def factor(obj: Any, name: str, prefix: str) -> tuple[str, Any, float]:
    """``(field, value, value / default)`` of the numeric setting ``name`` of the dataclass ``obj``."""
    value = getattr(obj, name)
    default = next(f.default for f in dataclasses.fields(obj) if f.name == name)
    return f"{prefix}{name}", value, value / default


def machine_memory() -> int:
    """Bytes of memory of this machine: physical memory, or a lower cgroup (container) limit."""
    total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
    except OSError:
        return total
    return min(total, int(limit)) if limit.isdigit() else total


def check_memory(jobs: dict[str, list[Need]], limit: int) -> None:
    """``ConfigError`` when a job's big allocations (``jobs``: "a train job" -> its needs) add up to more
    than ``limit`` bytes, naming the setting behind the biggest one: such a job would die mid-run with
    a MemoryError or be killed, after the run has started and written to the store."""
    for kind, needs in jobs.items():
        total = sum(n.nbytes for n in needs)
        if needs and total > limit:
            top = max(needs, key=lambda n: n.nbytes)
            raise ConfigError(f"{top.field}: {kind} would allocate about {total / GIB:,.1f} GiB, more than "
                              f"this machine's {limit / GIB:,.1f} GiB of memory (got {shown(top.value)}); "
                              "use a smaller value")


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters, for error messages (a 10,000-item list stays one short line;
    ``repr`` also escapes newlines, so a message stays on one line)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."
