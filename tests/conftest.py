"""Shared test configuration for the whole suite (science and harness)."""

from __future__ import annotations

from importlib import metadata


def pytest_report_header(config) -> list[str]:
    """The versions that decide the numbers, at the top of every test log (CI included)."""
    names = ("gtsam", "rerun-sdk", "numpy", "numba", "torch", "pyarrow", "typer")
    parts = []
    for n in names:
        try:
            parts.append(f"{n} {metadata.version(n)}")
        except metadata.PackageNotFoundError:
            parts.append(f"{n} missing")
    return ["explore-bench deps: " + ", ".join(parts)]
