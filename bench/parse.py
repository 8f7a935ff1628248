"""Parsing and bounds of command-line values, shared by every command (one rule each)."""

from __future__ import annotations

import re

from bench.errors import UsageError

#: Seeds are stored as int64: [0, 2^63).
MAX_SEED = 2**63
#: Run folder names: a plain, portable folder name.
NAME_RULE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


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
