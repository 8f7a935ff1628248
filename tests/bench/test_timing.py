"""``explore-bench timing``: bad values are one line and exit 2, ``--json`` writes the per-step
buckets with exactly the documented keys (the figures themselves are never asserted)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench.errors import UsageError
from bench.parse import parse_pairs
from bench.tools.timing import BUCKET_KEYS
from tests.bench.harness_helpers import invoke


@pytest.mark.parametrize("args, needle", [
    (["--profile", "bogus"], "unknown profile 'bogus'"),
    (["--trials", "0"], "--trials must be at least 1, got 0"),
    (["--trials", "two"], "Invalid value for '--trials'"),
    (["--split", "100:nope"], "unknown policy 'nope'"),
    (["--split", "100"], "--split items must be map_size:policy"),
    (["--split", "big:random"], "--split map size must be a number"),
    (["--split=-40:random"], "--split map size must be a positive number"),
    (["--bucket", "0"], "--bucket must be at least 1"),
    (["--seed", "-1"], "--seed must be at least 0"),
    (["--no-such-option"], "No such option: --no-such-option"),
    (["--against", "/nonexistent-checkout"], "--against /nonexistent-checkout: not a checkout of this project"),
    (["--pairs", "3"], "--pairs: repeats the --against comparison; give --against DIR too"),
    (["--pairs", "0", "--against", "."], "--pairs must be at least 1, got 0"),
])
def test_bad_values_are_one_line_and_exit_2(tmp_path, args, needle):
    out = tmp_path / "t.json"
    run = invoke("timing", "--json", str(out), *args)
    assert run.exit_code == 2, (run.stdout, run.stderr)
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("explore-bench: error: ") and needle in lines[0], run.stderr
    assert run.stdout == ""
    assert not out.exists()


def test_json_into_a_missing_folder_is_refused(tmp_path):
    run = invoke("timing", "--json", str(tmp_path / "missing" / "t.json"))
    assert run.exit_code == 2 and run.stderr.startswith("explore-bench: error: --json") and run.stdout == ""


def test_parse_split():
    assert parse_pairs("40:nearest, 100:random", "--split") == [(40.0, "nearest"), (100.0, "random")]
    with pytest.raises(UsageError, match="inf"):
        parse_pairs("inf:random", "--split")


def test_timing_writes_json(tmp_path):
    """The real command once (a subprocess, as a user runs it), on small maps."""
    out = tmp_path / "timing.json"
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, "-m", "bench.tools.timing", "--trials", "1",
                           "--split", "20:nearest,20:random", "--bucket", "20", "--json", str(out)],
                          cwd=root, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["profile"] == "paper" and doc["bucket"] == 20
    whole = doc["whole_trials"]
    assert whole["trials"] == 1 and len(whole["wall_s"]) == 1 and whole["wall_s"][0] > 0 and whole["steps"][0] > 4
    assert [(s["map_size"], s["policy"]) for s in doc["splits"]] == [(20.0, "nearest"), (20.0, "random")]
    for split in doc["splits"]:
        rows = [b for b in doc["buckets"] if (b["map_size"], b["policy"]) == (split["map_size"], split["policy"])]
        assert rows and all(tuple(b) == BUCKET_KEYS for b in rows)
        assert sum(b["steps"] for b in rows) == split["steps"]  # every step in exactly one bucket
        assert [b["poses_lo"] for b in rows] == sorted(b["poses_lo"] for b in rows)
        for b in rows:
            assert b["poses_hi"] == b["poses_lo"] + 19 and b["steps"] >= 1
            assert all(b[k] >= 0 for k in ("slam_s", "marginals_s", "vmap_s", "metrics_s", "total_s"))
        assert split["wall_s"] > 0 and split["target"] is None  # 20 m trials never reach 4500 poses
    assert f"20 m random trial 0: {doc['splits'][1]['steps']} steps" in proc.stdout


def test_the_timing_command_records_its_request(tmp_path):
    """``explore-bench timing`` (the typer command) and ``python -m bench.tools.timing`` build the same
    request; the JSON records it."""
    out = tmp_path / "t.json"
    run = invoke("timing", "--trials", "1", "--split", "20:nearest", "--bucket", "20", "--json", str(out))
    assert run.exit_code == 0, run.stderr
    doc = json.loads(out.read_text())
    assert doc["request"] == {"profile": "paper", "trials": 1, "seed": 0, "split": [[20.0, "nearest"]], "bucket": 20,
                              "json": str(out), "decisions": [], "gcn_trials": 2, "weights": None,
                              "against": None, "pairs": 1}
    assert doc["whole_trials"]["trials"] == 1 and "20 m nearest trial 0:" in run.stdout


def test_against_another_checkout_times_both_interleaved(tmp_path):
    """``--against DIR`` runs DIR's timing tool in a subprocess for the same split and prints the
    ratios; against this very checkout both trials take the same steps to the same end. With
    ``--pairs 2`` the second pair runs this tree first, and the median ratio is printed."""
    out = tmp_path / "timing.json"
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run([sys.executable, "-m", "bench.tools.timing", "--trials", "1", "--split", "20:random",
                           "--bucket", "20", "--json", str(out), "--against", str(root), "--pairs", "2"],
                          cwd=root, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    (split,) = json.loads(out.read_text())["splits"]
    there = split["against"]
    assert there["checkout"] == str(root)
    assert (there["split"]["steps"], there["split"]["reason"]) == (split["steps"], split["reason"])
    assert [b["poses_lo"] for b in there["buckets"]] and there["split"]["wall_s"] > 0
    assert there["split"]["cpu_s"] > 0 and split["cpu_s"] > 0
    assert "x faster here" in proc.stdout and f"{split['steps']} steps" in proc.stdout
    assert [p["here"]["steps"] for p in split["pairs"]] == [split["steps"]] * 2
    assert [p["there"]["steps"] for p in split["pairs"]] == [split["steps"]] * 2
    assert split["pairs"][0]["there"] == there["split"]
    assert "-- pair 1 of 2 (there first)" in proc.stdout and "-- pair 2 of 2 (here first)" in proc.stdout
    cpu = sorted(p["there"]["cpu_s"] / p["here"]["cpu_s"] for p in split["pairs"])
    assert f"(median {(cpu[0] + cpu[1]) / 2:.2f}x)" in proc.stdout.split("against over 2 pairs: CPU")[1]
