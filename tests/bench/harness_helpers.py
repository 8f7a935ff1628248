"""Helpers of the harness tests (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from typer.testing import CliRunner

from bench.cli import app

#: The README's default job, minus where it writes.
BASE_ARGS = ["run", "--trials", "2", "--policies", "nearest,random", "--map-sizes", "40"]


@dataclass
class Run:
    path: Path
    exit_code: int
    stdout: str
    stderr: str


def invoke(*args: str) -> Run:
    """Run the CLI in this process (typer's CliRunner); path is parsed from "run folder: ..."."""
    result = CliRunner().invoke(app, list(args))
    path = Path()
    for line in result.stdout.splitlines():
        if line.startswith("run folder: "):
            path = Path(line[len("run folder: "):])
    return Run(path, result.exit_code, result.stdout, result.stderr)


def rerun_binary() -> str:
    exe = Path(sys.executable).parent / "rerun"
    found = str(exe) if exe.exists() else shutil.which("rerun")
    assert found, "the rerun CLI (shipped with rerun-sdk) is not installed"
    return found


def verify_rrd(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([rerun_binary(), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
