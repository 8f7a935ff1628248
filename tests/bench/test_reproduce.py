"""explore-bench reproduce: the plans, the comparison rules, and the whole command on a tiny plan (two
trials of nearest and random at 40 m) whose committed numbers are a report of the shared base run."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import pytest

from bench.report.stats import FEW_PAIRS
from bench.reproduce import ALPHA, PLANS, compare_reports, load_plan, verdict
from tests.bench.harness_helpers import invoke

ROOT = Path(__file__).resolve().parents[2]

SUMMARY = ["map_size", "policy", "quantity", "n", "mean", "ci95_low", "ci95_high"]
PAIRED = ["map_size", "policy", "reference", "quantity", "n_pairs", "mean_difference", "t_ci95_low", "t_ci95_high",
          "t_p", "t_p_holm", "wilcoxon_p", "wilcoxon_p_holm", "left_out_trials"]


def _write(folder: Path, summary: list[list], paired: list[list]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, header, rows in (("summary.csv", SUMMARY, summary), ("paired.csv", PAIRED, paired)):
        with open(folder / name, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            w.writerows(rows)
    return folder


def _edit(path: Path, match: dict[str, str], changes: dict[str, str]) -> None:
    """Change the fields of the one row of a CSV that matches ``match``."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    hits = [r for r in rows if all(r[k] == v for k, v in match.items())]
    assert len(hits) == 1, (match, len(hits))
    hits[0].update(changes)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


# -- the plans ----------------------------------------------------------------------------------------------

def test_builtin_plans_are_the_runs_docs_reproducing_lists():
    """Every run of the two plans is a command of docs/reproducing.md's "what we ran" (and the lab
    section), with the same name, profile, policies, sizes, trials and seed, and back."""
    text = (ROOT / "docs" / "reproducing.md").read_text()
    documented = set()
    for m in re.finditer(r"explore-bench run (--profile lab )?--trials (\d+) --policies (\S+) --map-sizes (\S+) "
                         r"--seed (\d+) --workers 1 --no-record --name (\S+)`?", text):
        documented.add(("lab" if m[1] else "paper", int(m[2]), tuple(sorted(m[3].split(","))),
                        tuple(float(s) for s in m[4].split(",")), int(m[5]), m[6].rstrip("`")))
    planned = set()
    for name in PLANS:
        plan = load_plan(name)
        assert plan.name == name and plan.profile == name and not plan.record
        assert (plan.committed / "summary.csv").is_file() and (plan.committed / "paired.csv").is_file()
        for r in plan.runs:
            planned.add((plan.profile, r.trials, tuple(sorted(r.policies)), r.map_sizes, plan.seed, r.name))
    assert planned == documented
    assert len(planned) == 6


def test_plan_bad_input(tmp_path):
    with pytest.raises(Exception, match="unknown plan 'nope'; known: paper, lab"):
        load_plan("nope")
    bad = tmp_path / "bad.toml"
    bad.write_text("profile = 'paper'\n")
    with pytest.raises(Exception, match="not a valid plan"):
        load_plan(bad)


# -- the comparison rules (hand-made committed and new reports) ---------------------------------------------

def test_verdicts_are_sign_and_significance():
    assert verdict(0.3, ALPHA / 2) == "higher"
    assert verdict(-0.3, ALPHA / 2) == "lower"
    assert verdict(-0.3, ALPHA) == "level"
    assert verdict(0.3, float("nan")) == "level"


def test_compare_means_inside_overlap_and_missing(tmp_path):
    committed = _write(tmp_path / "c", [
        [40, "em", "distance", 50, 200.0, 190.0, 210.0],
        [40, "em", "steps", 50, 170.0, 165.0, 175.0],
        [40, "em", "final_explored", 50, 0.86, 0.85, 0.87],
        [40, "em", "decision_time_mean_s", 50, 0.006, 0.005, 0.007],   # wall clock: never compared
        [40, "em", "trials_done", 50, 50.0, "", ""],                     # a count: no interval
        [60, "em", "distance", 50, 500.0, 480.0, 520.0],
        [60, "em", "steps", 50, 400.0, 380.0, 420.0],
    ], [])
    new = _write(tmp_path / "n", [
        [40, "em", "distance", 50, 209.9, 200.0, 220.0],      # inside
        [40, "em", "steps", 50, 175.5, 170.0, 181.0],         # outside
        [40, "em", "final_explored", 5, 0.9, 0.869, 0.93],    # 5 of 50 trials: the intervals overlap
        [40, "em", "decision_time_mean_s", 50, 1.0, 0.9, 1.1],
        [40, "em", "trials_done", 50, 3.0, "", ""],
        [60, "em", "steps", 1, 900.0, "", ""],                # one trial of 50: no interval, not compared
    ], [])
    cmp = compare_reports(committed, new)
    by = {(m.map_size, m.quantity): m for m in cmp.means}
    assert set(by) == {(40.0, "distance"), (40.0, "steps"), (40.0, "final_explored"), (60.0, "distance"),
                       (60.0, "steps")}
    assert by[40.0, "distance"].agrees and by[40.0, "distance"].rule == "inside"
    assert not by[40.0, "steps"].agrees and "outside" in by[40.0, "steps"].note
    assert by[40.0, "final_explored"].agrees and by[40.0, "final_explored"].rule == "overlap"
    assert not by[60.0, "distance"].agrees and by[60.0, "distance"].note == "missing from the new report"
    assert by[60.0, "steps"].agrees is None and "too few trials to compare (1 of 50" in by[60.0, "steps"].note
    assert cmp.too_few_trials == [by[60.0, "steps"]] and cmp.counts()["too_few_trials"] == 1
    assert [d.quantity for d in cmp.differences] == ["steps", "distance"]
    assert not cmp.agrees
    _edit(new / "summary.csv", {"quantity": "final_explored"}, {"ci95_low": "0.8705"})  # no overlap any more
    assert not {m.quantity: m for m in compare_reports(committed, new).means}["final_explored"].agrees


def test_compare_verdicts_full_fewer_and_too_few_pairs(tmp_path):
    def row(q, n, mean, p_holm):
        return [40, "gcn", "em", q, n, mean, "", "", p_holm, p_holm, "", "", ""]

    committed = _write(tmp_path / "c", [], [
        row("distance", 50, 17.0, 0.01),                 # higher
        row("steps", 50, 2.0, 0.6),                      # level
        row("final_landmark_uncertainty", 50, 0.3, 1e-4),
        row("final_map_entropy", 50, -1.0, 0.5),
        row("decisions", 50, 5.0, 1e-5),
        row("decision_time_mean_s", 50, -0.007, 1e-9),   # wall clock: never compared
    ])
    new = _write(tmp_path / "n", [], [
        row("distance", 50, 17.0, 0.2),                  # level now: differs
        row("steps", 50, 2.0, 0.7),                      # level: agrees
        row("final_landmark_uncertainty", FEW_PAIRS, 0.1, 0.3),   # fewer pairs, sign kept: agrees
        row("final_map_entropy", FEW_PAIRS, -2.0, 0.001),          # fewer pairs, level became lower: differs
        row("decisions", FEW_PAIRS - 1, -5.0, 1e-3),               # too few pairs: not compared
        row("decision_time_mean_s", 50, 3.0, 1e-9),
    ])
    cmp = compare_reports(committed, new)
    by = {v.quantity: v for v in cmp.verdicts}
    assert "decision_time_mean_s" not in by
    assert by["distance"].committed_verdict == "higher" and by["distance"].verdict == "level"
    assert by["distance"].agrees is False and by["distance"].note == "committed higher, now level"
    assert by["steps"].agrees is True
    assert by["final_landmark_uncertainty"].agrees is True and "sign kept" in by["final_landmark_uncertainty"].note
    assert by["final_map_entropy"].agrees is False
    assert by["decisions"].agrees is None and [v.quantity for v in cmp.too_few] == ["decisions"]
    assert "too few pairs" in by["decisions"].note
    doc = cmp.to_dict()
    assert doc["agrees"] is False and doc["counts"]["too_few_pairs"] == 1 and doc["counts"]["differences"] == 2
    assert any(d.startswith("40 m gcn distance vs em: committed higher") for d in doc["differences"])


# -- the whole command on a tiny plan ------------------------------------------------------------------------

@pytest.fixture
def tiny(base_run, tmp_path) -> Path:
    """A plan of the base run (2 trials of nearest and random at 40 m, paper profile, seed 0) whose
    committed numbers are the base run's report."""
    res = invoke("report", str(base_run.path), "--out", str(tmp_path / "committed"), "--no-rrd")
    assert res.exit_code == 0, res.stderr
    plan = tmp_path / "tiny.toml"
    plan.write_text('profile = "paper"\nseed = 0\ncommitted = "committed"\n\n[[runs]]\nname = "base"\n'
                    'policies = ["nearest", "random"]\nmap_sizes = [40]\ntrials = 2\n')
    return plan


@pytest.mark.slow  # four reports with every figure: CI runs it, the quick check leaves it out
def test_reproduce_tiny_plan_partial_grown_agrees_and_a_changed_number_differs(tiny, tmp_path):
    out = tmp_path / "rec"
    # bad input: one line, exit 2, nothing written
    for args, msg in ((["--trials", "3"], "--trials must be between 1 and 2"),
                      (["--committed", str(tmp_path / "none")], "the committed numbers are missing")):
        res = invoke("reproduce", str(tiny), "--out", str(out), *args)
        assert res.exit_code == 2 and msg in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert not out.exists()
    res = invoke("reproduce", "nope", "--out", str(out))
    assert res.exit_code == 2 and "unknown plan 'nope'" in res.stderr and not out.exists()

    # a partial check: one trial per run; every mean has too few trials and every verdict too few
    # pairs, and it says so
    res = invoke("reproduce", str(tiny), "--out", str(out), "--trials", "1", "--executor", "serial", "--json")
    assert res.exit_code == 0, res.stdout + res.stderr
    doc = json.loads(res.stdout)
    assert doc["agrees"] and doc["counts"]["verdicts"] > 0
    assert doc["counts"]["too_few_pairs"] == doc["counts"]["verdicts"]
    assert all("too few pairs to compare (1 of 2" in line for line in doc["too_few_pairs"])
    assert {m["n"] for m in doc["means"]} == {1}
    assert doc["counts"]["too_few_trials"] == doc["counts"]["means"] > 0

    # the same command without --trials grows the folder to the plan's count, and everything agrees
    res = invoke("reproduce", str(tiny), "--out", str(out), "--executor", "serial")
    assert res.exit_code == 0, res.stdout + res.stderr
    assert "run base grows by 2 trials" in res.stderr
    assert "agrees: 20 of 20 means and 8 of 8 verdicts agree" in res.stdout
    report = out / "tiny-report"
    assert (report / "summary.csv").is_file() and (report / "comparison.md").is_file()
    saved = json.loads((report / "comparison.json").read_text())
    assert saved["agrees"] and saved["counts"]["too_few_pairs"] == 0

    # a committed number changed on purpose: named, exit 1; and a flipped verdict
    changed = tmp_path / "changed"
    shutil.copytree(tmp_path / "committed", changed)
    _edit(changed / "summary.csv", {"policy": "random", "quantity": "distance"},
          {"ci95_low": "1000.0", "ci95_high": "1100.0"})
    _edit(changed / "paired.csv", {"policy": "random", "quantity": "steps"}, {"mean_difference": "-5.0",
                                                                             "t_p_holm": "0.001"})
    res = invoke("reproduce", str(tiny), "--out", str(out), "--executor", "serial", "--committed", str(changed))
    assert res.exit_code == 1, res.stdout + res.stderr
    differs = [line for line in res.stdout.splitlines() if line.startswith("differs: ")]
    assert len(differs) == 2, res.stdout
    assert differs[0].startswith("differs: 40 m random distance: committed ") and "outside" in differs[0]
    assert differs[1].startswith("differs: 40 m random steps vs nearest: committed lower")
    assert "DIFFERS: 19 of 20 means and 7 of 8 verdicts agree" in res.stdout


@pytest.mark.faults  # a real SIGINT to a real process: CI runs it, the quick check leaves it out
def test_ctrl_c_then_the_same_command_finishes_the_rest(tmp_path):
    """reproduce in a subprocess, SIGINT once a trial is in flight: exit 130 with one line that
    gives the command to resume; that command then finishes the plan (nothing done twice)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    _write(tmp_path / "committed", [], [])  # no committed rows: the comparison has nothing to differ on
    plan = tmp_path / "p.toml"
    plan.write_text('profile = "paper"\nseed = 0\ncommitted = "committed"\n\n[[runs]]\nname = "a"\n'
                    'policies = ["nearest"]\nmap_sizes = [80]\ntrials = 4\n')
    out = tmp_path / "out"
    args = [sys.executable, "-m", "bench.cli", "reproduce", str(plan), "--out", str(out), "--workers", "2"]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while True:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "no trial started in time"
        try:
            if any(e["status"] == "running" for e in json.loads((out / "a" / "manifest.json").read_text())["trials"]):
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    resume = f"explore-bench reproduce {plan} --out {out} --executor local --workers 2"
    assert [line for line in err.splitlines() if "error" in line] == [
        f"explore-bench: error: interrupted by SIGINT in run a; finished trials are kept; resume with: {resume}"], err
    manifest = json.loads((out / "a" / "manifest.json").read_text())
    assert manifest["status"] == "interrupted"
    kept = sum(e["status"] == "done" for e in manifest["trials"])
    res = invoke("reproduce", str(plan), "--out", str(out), "--executor", "local", "--workers", "2")
    assert res.exit_code == 0, res.stdout + res.stderr
    if kept:
        assert f"resuming {out / 'a'}: {kept} of 4 trials already done" in res.stderr
    manifest = json.loads((out / "a" / "manifest.json").read_text())
    assert manifest["status"] == "done" and manifest["counts"] == {"done": 4}
    assert len(manifest["sessions"]) == 2
    assert "agrees: 0 of 0 means and 0 of 0 verdicts" in res.stdout
