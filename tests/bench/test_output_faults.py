"""Issue 27 cases 11, 13, 15: damaged inputs of export, report and dataset, and weight files, give
one line on stderr (exit 2), not a traceback, and nothing else (no progress bar, no torch warning,
no native rerun log lines) comes before it."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from tests.bench.harness_helpers import invoke

REPO = Path(__file__).resolve().parents[2]


def _one_line(stderr: str, *needles: str) -> str:
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("explore-bench: error: "), lines[0]
    assert "\x1b[" not in lines[0]
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


def _cli(*args: str, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, PYTHONPATH=str(REPO), **(env or {})))


@pytest.mark.parametrize("table", ["trials", "steps"])
def test_export_of_a_damaged_table_is_one_line(base_copy, tmp_path, table):
    """case 11: an ArrowInvalid traceback (report and compare already said one line)."""
    (base_copy / f"{table}.parquet").write_bytes(b"PAR1 not a parquet file at all PAR1")
    out = tmp_path / "tum"
    run = invoke("export", str(base_copy), "--out", str(out))
    assert run.exit_code == 2, (run.stdout, run.stderr)
    _one_line(run.stderr, f"{base_copy} holds tables that cannot be read", "ArrowInvalid")
    assert not out.exists()


@pytest.mark.parametrize("config", ["a string", {"40": "not a config"}, ["a", "list"]])
def test_a_manifest_whose_config_is_not_an_object_is_one_line(base_copy, tmp_path, config):
    """case 13: report on a manifest whose config is a string raised AttributeError."""
    path = base_copy / "manifest.json"
    m = json.loads(path.read_text())
    m["config"] = config
    path.write_text(json.dumps(m))
    for args in (["report", str(base_copy), "--out", str(tmp_path / "r"), "--no-rrd"], ["status", str(base_copy)]):
        run = invoke(*args)
        assert run.exit_code == 2, (args, run.stdout, run.stderr)
        _one_line(run.stderr, "cannot be read as a run manifest", "'config'")
    assert not (tmp_path / "r").exists()


def test_a_damaged_dataset_json_is_one_line_naming_the_file_without_a_progress_bar(tmp_path):
    """case 15: the JSON error named no file, and the progress bar came before it."""
    folder = tmp_path / "ds"
    folder.mkdir()
    (folder / "dataset.json").write_text("{oops")
    proc = _cli("dataset", str(folder), "--maps", "1", "--workers", "1")
    assert proc.returncode == 2, proc.stderr
    _one_line(proc.stderr, f"{folder / 'dataset.json'} is not valid JSON", "line 1 column 2")
    assert sorted(p.name for p in folder.iterdir()) == ["dataset.json"]


def test_weight_files_that_do_not_fit_are_one_line_that_says_why(tmp_path):
    """case 15: torch's 2-line UserWarning came before the line for a plain pickle, and a state dict
    of other shapes was cut to "Error(s) in loading state_dict for GCN:"."""
    import torch

    from explore.gcn import FORMAT, shipped_weights
    from explore.weights import pack, unpack

    plain = tmp_path / "plain.pt"
    plain.write_bytes(pickle.dumps({"format": FORMAT}, protocol=4))
    meta, state, _ = unpack(shipped_weights("paper"), FORMAT, "GCN")
    state = dict(state)
    state["lin1.weight"] = torch.zeros(tuple(s + 1 for s in state["lin1.weight"].shape))
    shape = tmp_path / "shape.pt"
    pack(FORMAT, meta, state, shape)
    out = tmp_path / "o"
    proc = _cli("run", "--trials", "1", "--policies", "gcn", "--weights", str(plain), "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    _one_line(proc.stderr, f"GCN weights file {plain} is corrupt or not a torch file")
    proc = _cli("run", "--trials", "1", "--policies", "gcn", "--weights", str(shape), "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    line = _one_line(proc.stderr, f"GCN weights {shape} do not match the model: size mismatch for lin1.weight: "
                                  "copying a param with shape torch.Size")
    assert "Error(s) in loading" not in line
    assert not out.exists() or not any(out.iterdir())


@pytest.fixture
def full_disk(tmp_path):
    """A real 300 kB tmpfs (mounting needs root; skipped elsewhere)."""
    mnt = tmp_path / "full"
    mnt.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


NOISY_PLUGIN = '''
import os, sys, time
import numpy as np
import rerun as rr

rec = rr.RecordingStream("noisy")
rec.save(os.environ["NOISY_TARGET"])
rng = np.random.default_rng()
for _ in range(200):  # far more than the disk holds: rerun's file sink logs ERROR and WARN lines
    rec.log("points", rr.Points2D(rng.random((1000, 2))))
time.sleep(2)
rec.memory_recording()  # off the full disk, so that the process ends (the hang is not this test's)
'''


def test_rerun_native_log_lines_are_off_in_the_cli(tmp_path, full_disk):
    """case 15: rerun's file sink logged coloured ERROR/WARN lines on a full disk (colour codes
    although stderr was no terminal), before the CLI's one line. Here a plugin loaded by the CLI
    (after its start-up, as a command would) writes a recording onto a full tmpfs; outside the CLI
    the same code prints those lines, inside it nothing."""
    (tmp_path / "noisyplug.py").write_text(NOISY_PLUGIN)
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}:{REPO}", NOISY_TARGET=str(full_disk / "a.rrd"))
    for var in ("RUST_LOG", "NO_COLOR"):  # as a user's shell has them (an in-process CLI test sets both)
        env.pop(var, None)
    bare = subprocess.run([sys.executable, "-c", "import noisyplug"], env=env, capture_output=True, text=True,
                          timeout=120)
    assert "No space left on device" in bare.stderr and "\x1b[" in bare.stderr, bare.stderr  # the fault is real
    (full_disk / "a.rrd").unlink()
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "policies"], capture_output=True, text=True,
                          timeout=120, env=dict(env, EXPLORE_BENCH_PLUGINS="noisyplug"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == "", proc.stderr
    assert "nearest" in proc.stdout
