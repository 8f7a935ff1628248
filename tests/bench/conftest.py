"""Fixtures of the harness tests: one real run of both baseline policies through the CLI, shared
by the tests that only read it (tests that change a run work on a copy)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.bench.harness_helpers import BASE_ARGS, Run, invoke


@pytest.fixture(scope="session")
def base_run(tmp_path_factory) -> Run:
    """Two trials of nearest and random at 40 m on the local process pool (2 workers)."""
    out = tmp_path_factory.mktemp("out")
    run = invoke(*BASE_ARGS, "--out", str(out), "--name", "base", "--workers", "2", "--executor", "local")
    assert run.exit_code == 0, run.stderr
    assert run.path == out / "base"
    return run


@pytest.fixture
def base_copy(base_run, tmp_path) -> Path:
    """A private copy of the base run folder (for tests that resume or change it)."""
    dst = tmp_path / "out" / "base"
    shutil.copytree(base_run.path, dst)
    return dst
