"""Parsing and bounds of command-line values, shared by every command (one rule each)."""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Any

from bench.errors import UsageError

#: Seeds are stored as int64: [0, 2^63).
MAX_SEED = 2**63
#: Run folder names: a plain, portable folder name.
NAME_RULE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
#: Largest ``--config`` file read, bytes (every field of every section takes a few kB).
MAX_CONFIG_BYTES = 1 << 20


def parse_int(text: str | int, option: str, minimum: int, maximum: int | None = None) -> int:
    """An integer option in [minimum, maximum] (UsageError naming the option otherwise)."""
    try:
        value = int(str(text).strip())
    except ValueError:
        raise UsageError(f"{option} must be an integer, got {text!r}") from None
    if value < minimum:
        raise UsageError(f"{option} must be at least {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise UsageError(f"{option} must be at most {maximum}, got {value}")
    return value


def parse_seed(text: str | int, option: str = "--seed") -> int:
    return parse_int(text, option, 0, MAX_SEED - 1)


def parse_list(text: str, option: str) -> list[str]:
    items = [p.strip() for p in str(text).split(",")]
    if not any(items) or not all(items):
        raise UsageError(f"{option} must be a comma-separated list without empty items, got {text!r}")
    return items


def check_name(name: str, option: str = "--name") -> None:
    if not NAME_RULE.match(name):
        raise UsageError(f"{option} must be 1-100 letters, digits, '.', '_' or '-' (not starting with '.', '_' "
                         f"or '-'), got {name!r}")


def parse_value(text: str) -> Any:
    """The value of a ``KEY=VALUE`` option: a TOML value when it reads as one (``8``, ``0.01``,
    ``true``, ``"oracle"``, ``[1, 2, 0.5]``), else the text itself (``oracle``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def toml_value(value: Any) -> str:
    """A value written back as the TOML text ``parse_value`` reads (for the reproducing command)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    return json.dumps(str(value))


def parse_assignments(items: list[str] | None, option: str, what: str) -> dict[str, dict[str, Any]]:
    """``PREFIX.KEY=VALUE`` items (repeatable options) -> {prefix: {key: value}}. ``what`` names
    the prefix in messages ("NAME", "SECTION"). A key given twice is refused."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        left, eq, raw = item.partition("=")
        prefix, dot, key = left.strip().partition(".")
        if not eq or not dot or not prefix or not key or "." in key:
            raise UsageError(f"{option} must look like {what}.KEY=VALUE, got {item!r}")
        if key in out.get(prefix, {}):
            raise UsageError(f"{option} {prefix}.{key} is given twice")
        out.setdefault(prefix, {})[key] = parse_value(raw.strip())
    return out


def parse_aliases(items: list[str] | None, option: str = "--policy-alias") -> dict[str, str]:
    """``ALIAS=POLICY`` items -> {alias: policy} (names checked by the caller)."""
    out: dict[str, str] = {}
    for item in items or []:
        alias, eq, target = (p.strip() for p in item.partition("="))
        if not eq or not alias or not target:
            raise UsageError(f"{option} must look like ALIAS=POLICY, got {item!r}")
        if alias in out:
            raise UsageError(f"{option} {alias} is given twice")
        out[alias] = target
    return out


def read_config_file(path: str | Path, option: str = "--config") -> dict[str, dict[str, Any]]:
    """A TOML file of config sections (``[sensor]\\nmax_range = 8``) -> {section: {field: value}};
    UsageError (one line) when it cannot be read, is not TOML, or is not made of tables."""
    try:
        with open(path, "rb") as f:  # at most the limit: /dev/zero or a huge file must not fill memory
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise UsageError(f"{option} {path} cannot be read: {exc.strerror or exc}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise UsageError(f"{option} {path} is larger than {MAX_CONFIG_BYTES // 1024} KiB; a config file holds "
                         "a few sections of fields")
    try:
        text = raw.decode()
    except UnicodeDecodeError:
        raise UsageError(f"{option} {path} is not a text file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{option} {path} is not TOML: {exc}".splitlines()[0]) from None
    for section, values in data.items():
        if not isinstance(values, dict):
            raise UsageError(f"{option} {path}: {section} must be a [section] table of fields (e.g. [sensor] "
                             "max_range = 8), got a value")
        for key, value in values.items():
            if isinstance(value, dict):
                raise UsageError(f"{option} {path}: {section}.{key} is a table; config sections hold fields")
    return data


def merge_assignments(*layers: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Later layers win, field by field."""
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for section, values in layer.items():
            out.setdefault(section, {}).update(values)
    return out


def parse_sizes(text: str, maps_per_round: int, option: str = "--dagger-sizes") -> tuple[tuple[float, int], ...]:
    """``--dagger-sizes``: comma-separated SIZE[:MAPS] (MAPS defaults to ``maps_per_round``), e.g.
    ``40,60:30,100:15`` -> ((40.0, maps_per_round), (60.0, 30), (100.0, 15)); UsageError (one line)
    on text of another form (the bounds are ``DaggerConfig``'s)."""
    out: list[tuple[float, int]] = []
    for part in str(text).split(","):
        size, sep, maps = part.strip().partition(":")
        try:
            out.append((float(size), int(maps) if sep else maps_per_round))
        except ValueError:
            raise UsageError(f"{option} wants SIZE[:MAPS],... (e.g. 40,60:30,100:15), got {text!r}") from None
    return tuple(out)


def parse_pairs(text: str, option: str) -> list[tuple[float, str]]:
    """``"40:nearest,100:random"`` -> [(40.0, "nearest"), (100.0, "random")]: map sides (positive,
    finite) with a name each; UsageError (one line) otherwise (the names are checked by the caller)."""
    out = []
    for item in str(text).split(","):
        size, sep, name = item.strip().partition(":")
        if not sep:
            raise UsageError(f"{option} items must be map_size:policy, got {item!r}")
        try:
            value = float(size)
        except ValueError:
            raise UsageError(f"{option} map size must be a number, got {size!r}") from None
        if not (value > 0 and value < float("inf")):
            raise UsageError(f"{option} map size must be a positive number, got {size!r}")
        out.append((value, name))
    return out


def parse_sizes_list(text: str, option: str) -> tuple[float, ...]:
    """``"40,100"`` -> (40.0, 100.0); UsageError (one line) otherwise."""
    try:
        return tuple(float(x) for x in str(text).split(","))
    except ValueError:
        raise UsageError(f"{option} must be comma-separated map sizes, got {text!r}") from None


def parse_decisions(items: list[str] | None, shorthands: dict[str, str | None] | None = None,
                    option: str = "--decisions") -> tuple[tuple[str, tuple[float, ...]], ...]:
    """``timing --decisions MODEL=L1,L2`` (repeatable), after the shorthands ``--MODEL L1,L2`` given
    (``shorthands``: model -> text or None) -> ((model, (L1, L2)), ...); UsageError (one line) on
    text of another form (the models are checked by the request)."""
    out = [(m, parse_sizes_list(text, f"--{m}")) for m, text in (shorthands or {}).items() if text is not None]
    for item in items or ():
        model, sep, sizes = str(item).partition("=")
        if not sep or not model.strip():
            raise UsageError(f"{option} items must be MODEL=L1,L2 (e.g. gnn=40,100), got {item!r}")
        out.append((model.strip(), parse_sizes_list(sizes, f"{option} {model.strip()}")))
    return tuple(out)
