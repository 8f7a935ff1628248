"""bench.report: the statistics against hand-computed values, pairing by trial index (never row
order), a report over real tiny runs (every figure, the summary, a verified report.rrd), and the
bad-input cases (one line, exit code 2, nothing touched)."""

from __future__ import annotations

import csv
import itertools
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from bench import report as R
from bench.cli import app
from bench.requests import ExecutorRequest
from bench.run_request import RunOptions
from bench.runner import execute, plan_run
from tests.bench.harness_helpers import verify_rrd


# -- statistics on small fixed tables -------------------------------------------------------------
def test_hold_resample_holds_between_before_and_after():
    x = np.array([1.0, 2.0, 3.0])
    y = np.array([10.0, 20.0, 30.0])
    got = R.hold_resample(x, y, np.array([0.0, 1.0, 1.5, 2.0, 2.99, 3.0, 7.0]))
    # before the first sample: the first value; between samples: the earlier one; after the end: the last
    assert got.tolist() == [10.0, 10.0, 10.0, 20.0, 20.0, 30.0, 30.0]


def test_hold_resample_ties_take_the_last_sample_and_order_is_checked():
    # distance does not grow while the robot turns: several samples at one distance, the last one counts
    x = np.array([0.0, 1.0, 1.0, 1.0, 2.0])
    y = np.array([5.0, 4.0, 3.0, 2.0, 1.0])
    assert R.hold_resample(x, y, np.array([0.5, 1.0, 1.5, 2.0])).tolist() == [5.0, 2.0, 2.0, 1.0]
    with pytest.raises(ValueError):
        R.hold_resample(np.array([0.0, 2.0, 1.0]), np.zeros(3), np.zeros(1))


def test_t_interval_and_band_by_hand():
    # mean 2.5, sample sd sqrt(5/3), t(0.975, 3) = 3.182446305 (table value)
    m, lo, hi, n = R.t_interval([4.0, 1.0, 3.0, 2.0, float("nan")])
    half = 3.182446305 * math.sqrt(5 / 3) / 2
    assert n == 4 and m == 2.5
    assert lo == pytest.approx(2.5 - half, abs=1e-8) and hi == pytest.approx(2.5 + half, abs=1e-8)
    one = R.t_interval([7.0])
    assert one[0] == 7.0 and math.isnan(one[1]) and math.isnan(one[2]) and one[3] == 1
    assert R.t_interval([])[3] == 0
    mean, blo, bhi = R.band(np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]]))
    assert mean.tolist() == [2.5, 0.0]
    assert blo[0] == pytest.approx(2.5 - half, abs=1e-8) and bhi[1] == 0.0


def _exact_wilcoxon_two_sided(d: list[float]) -> float:
    """Independent reference: enumerate all 2^n sign patterns of the ranks of |d| (no ties, no zeros)."""
    a = np.abs(np.asarray(d))
    ranks = np.argsort(np.argsort(a)) + 1
    w_plus = ranks[np.asarray(d) > 0].sum()
    sums = [sum(r for r, s in zip(ranks, signs) if s) for signs in itertools.product([0, 1], repeat=len(d))]
    lower = sum(1 for s in sums if s <= w_plus) / len(sums)
    upper = sum(1 for s in sums if s >= w_plus) / len(sums)
    return min(1.0, 2 * min(lower, upper))


def test_wilcoxon_p_against_hand_and_enumeration():
    d = [1.5, -0.5, 2.0, 3.0, -1.0, 2.5]
    # ranks of |d|: 0.5->1, 1->2, 1.5->3, 2->4, 2.5->5, 3->6; W- = 1 + 2 = 3; subsets of {1..6} with
    # sum <= 3: {}, {1}, {2}, {3}, {1,2}: p = 2 * 5 / 64
    assert R.wilcoxon_p(d) == pytest.approx(2 * 5 / 64, abs=1e-12)
    assert _exact_wilcoxon_two_sided(d) == pytest.approx(2 * 5 / 64, abs=1e-12)
    d2 = [0.9, -2.2, 1.7, 3.1, 0.4, -0.25, 2.6, 1.2, 4.4]
    assert R.wilcoxon_p(d2) == pytest.approx(_exact_wilcoxon_two_sided(d2), abs=1e-12)
    assert math.isnan(R.wilcoxon_p([0.0, 0.0]))


def test_paired_difference_pairs_by_trial_index_and_reports_the_left_out():
    values = {3: 5.0, 0: 1.0, 1: 2.0}             # trial 3 only for the policy
    reference = {1: 1.0, 0: 0.5, 2: 9.0, 4: math.nan}   # trial 2 only for EM, trial 4 NaN
    p = R.paired_difference(values, reference, quantity="q")
    assert p.trials == (0, 1) and p.differences == (0.5, 1.0)
    assert p.left_out == (2, 3, 4)
    half = 12.706204736174707 * math.sqrt(0.125) / math.sqrt(2)  # t(0.975, 1) s / sqrt(n), s of [0.5, 1]
    assert p.mean == 0.75
    assert p.ci_low == pytest.approx(0.75 - half, rel=1e-12) and p.ci_high == pytest.approx(0.75 + half, rel=1e-12)


def test_first_crossing_is_strictly_above_the_target():
    assert R.first_crossing(np.array([0.1, 0.85, 0.86, 0.9]), 0.85) == 2
    assert R.first_crossing(np.array([0.1, 0.5]), 0.85) is None


# -- real tiny runs ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory) -> tuple[Path, Path]:
    """2 trials of nearest, random and em at 40 m, and 1 trial of nearest at 60 m with the same seed
    (a second run folder: the report merges them; 60 m lacks every policy but nearest)."""
    out = tmp_path_factory.mktemp("runs")
    paths = []
    for name, kw in (("tiny40", dict(trials=2, policies=("nearest", "random", "em"), map_sizes=(40.0,))),
                     ("tiny60", dict(trials=1, policies=("nearest",), map_sizes=(60.0,)))):
        plan = plan_run(RunOptions(out=out, name=name, executor=ExecutorRequest("serial", 1), record=False, seed=0,
                                   **kw))
        outcome = execute(plan)
        assert outcome.status == "done"
        paths.append(plan.path)
    return paths[0], paths[1]


FIGURES = ("fig4abc_40m", "fig4d_decision_time", "fig5_entropy_vs_distance", "fig6_uncertainty_by_size",
           "curves_60m")


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_report_over_real_runs_writes_every_figure_and_the_summary(tiny_runs, tmp_path):
    run40, run60 = tiny_runs
    out = tmp_path / "rep"
    res = CliRunner().invoke(app, ["report", str(run40), str(run60), "--out", str(out), "--figure-width", "3.5",
                                   "--font-size", "7"])
    assert res.exit_code == 0, res.stderr
    assert f"report folder: {out}" in res.stdout
    for stem in FIGURES:
        for ext in ("pdf", "png", "svg"):
            f = out / f"{stem}.{ext}"
            assert f.is_file() and f.stat().st_size > 5000, f
    assert (out / "fig4abc_40m.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "fig4abc_40m.pdf").read_bytes()[:5] == b"%PDF-"
    from PIL import Image

    with Image.open(out / "fig4abc_40m.png") as im:  # 3.5 in at 300 dpi
        assert abs(im.size[0] - 3.5 * 300) <= 2, im.size
    assert "fewer than 10 pairs at 40 m (2 pairs)" in res.stderr
    assert b"<svg" in (out / "fig6_uncertainty_by_size.svg").read_bytes()[:2000]
    # what is missing is said, not a crash: no gcn anywhere, 60 m has only nearest, no 80/100 m
    assert "no 40 m trials of gcn" in res.stderr
    assert "fig5: no trials at 80, 100 m" in res.stderr
    assert "fig5: no 60 m trials of random, em, gcn" in res.stderr

    # summary.csv: final metrics against an independent mean over trials.parquet
    trials = pq.read_table(run40 / "trials.parquet").to_pylist()
    rows = _csv(out / "summary.csv")
    for pol in ("nearest", "random", "em"):
        for q in ("final_landmark_uncertainty", "final_max_pose_uncertainty", "final_map_entropy", "distance"):
            want = np.mean([t[q] for t in trials if t["policy"] == pol])
            got = [r for r in rows if r["map_size"] == "40" and r["policy"] == pol and r["quantity"] == q]
            assert len(got) == 1 and got[0]["n"] == "2"
            assert float(got[0]["mean"]) == pytest.approx(want, rel=1e-12)
        dec = pq.read_table(run40 / "decisions.parquet").to_pylist()
        times = np.array([d["decision_time_s"] for d in dec if d["policy"] == pol])
        med = [r for r in rows
               if r["policy"] == pol and r["map_size"] == "40" and r["quantity"] == "decision_time_median_s"]
        assert float(med[0]["mean"]) == pytest.approx(float(np.median(times)), rel=1e-12)
    assert any(r["map_size"] == "60" and r["policy"] == "nearest" for r in rows)

    # paired.csv: nearest - em by trial index, against the trials table
    pairs = _csv(out / "paired.csv")
    got = [p for p in pairs if p["map_size"] == "40" and p["policy"] == "nearest"
           and p["quantity"] == "final_landmark_uncertainty"]
    by = {(t["trial"], t["policy"]): t["final_landmark_uncertainty"] for t in trials}
    want = np.mean([by[(k, "nearest")] - by[(k, "em")] for k in (0, 1)])
    assert len(got) == 1 and got[0]["n_pairs"] == "2" and got[0]["left_out_trials"] == ""
    assert float(got[0]["mean_difference"]) == pytest.approx(want, rel=1e-12)
    assert not any(p["map_size"] == "60" for p in pairs)   # no em at 60 m: nothing to pair

    md = (out / "summary.md").read_text()
    for text in ("## 40 m maps", "## 60 m maps", "Paired differences against em", "| nearest |", "| em |",
                 "fig4abc_40m.png", "no em trials", "report.rrd"):
        assert text in md, text
    verify = verify_rrd(out / "report.rrd")
    assert verify.returncode == 0, verify.stderr


def _rewrite(path: Path, name: str, fn) -> None:
    table = pq.read_table(path / f"{name}.parquet")
    pq.write_table(fn(table), path / f"{name}.parquet")


def _stats(run_dirs: list[Path], out: Path):
    """The statistics and tables of a report, without the figures (fast)."""
    data = R.load_runs(run_dirs)
    rows = R.summarize(data)
    pairs, notes = R.paired_all(data)
    out.mkdir()
    R.write_tables(data, rows, pairs, data.notes + notes, out, [])
    return pairs, data.notes + notes


def test_pairing_ignores_row_order_and_leaves_out_a_missing_trial(tiny_runs, tmp_path):
    run40, _ = tiny_runs
    base, _ = _stats([run40], tmp_path / "a")
    # the same tables with every row shuffled give the same statistics
    shuffled = tmp_path / "shuffled"
    shutil.copytree(run40, shuffled)
    rng = np.random.default_rng(5)
    for name in ("steps", "decisions", "trials"):
        _rewrite(shuffled, name, lambda t: t.take(pa.array(rng.permutation(t.num_rows))))
    again, _ = _stats([shuffled], tmp_path / "b")
    assert [(p.map_size, p.policy, p.quantity, p.trials, p.differences) for p in again] == \
           [(p.map_size, p.policy, p.quantity, p.trials, p.differences) for p in base]
    assert len(base) == 2 * len(R.PAIRED) and all(p.trials == (0, 1) for p in base)
    a, b = (tmp_path / "a" / "summary.csv").read_text(), (tmp_path / "b" / "summary.csv").read_text()
    assert a == b

    # trial 1 of random failed: it is left out of random's pairs (and said), the others are unchanged
    holed = tmp_path / "holed"
    shutil.copytree(run40, holed)

    def fail_random_1(t: pa.Table) -> pa.Table:
        rows = t.to_pylist()
        for r in rows:
            if r["policy"] == "random" and r["trial"] == 1:
                r["status"], r["error"] = "failed", "RuntimeError: injected"
        return pa.Table.from_pylist(rows, schema=t.schema)

    _rewrite(holed, "trials", fail_random_1)
    pairs, notes = _stats([holed], tmp_path / "c")
    rnd = [p for p in pairs if p.policy == "random" and p.quantity == "distance"][0]
    assert rnd.trials == (0,) and rnd.left_out == (1,)
    near = [p for p in pairs if p.policy == "nearest" and p.quantity == "distance"][0]
    assert near.trials == (0, 1)
    assert any("trials 1 finished for only one" in n for n in notes)
    assert any("trial 1 random: failed (RuntimeError: injected)" in n for n in notes)
    assert "| random | 1 (+1 failed) |" in (tmp_path / "c" / "summary.md").read_text()


# -- bad input ----------------------------------------------------------------------------------------
def _bad(*args: str) -> str:
    res = CliRunner().invoke(app, ["report", *args])
    assert res.exit_code == 2, (res.exit_code, res.stdout, res.stderr)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("explore-bench: error: "), res.stderr
    return lines[0]


def test_report_over_an_empty_or_foreign_folder_is_one_line_and_exit_2(tmp_path, tiny_runs):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no manifest.json" in _bad(str(empty))
    assert list(empty.iterdir()) == []          # nothing written, not even a report folder

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("hello")
    assert "is not an explore-bench run folder" in _bad(str(foreign))
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]

    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.json").write_text(json.dumps({"format": "something-else/9"}))
    assert "format" in _bad(str(other))
    (other / "manifest.json").write_text("{not json")
    assert "cannot be read" in _bad(str(other))

    assert "does not exist" in _bad(str(tmp_path / "nowhere"))

    run40, _ = tiny_runs
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    shutil.copy(run40 / "manifest.json", unfinished / "manifest.json")
    assert "has no steps.parquet" in _bad(str(unfinished))

    target = tmp_path / "a-file"
    target.write_text("keep me")
    assert "is not a folder" in _bad(str(run40), "--out", str(target))
    assert target.read_text() == "keep me"


def test_runs_that_cannot_be_paired_are_refused(tmp_path, tiny_runs):
    run40, _ = tiny_runs
    # another root seed: trial k is another world
    reseeded = tmp_path / "reseeded"
    shutil.copytree(run40, reseeded)
    m = json.loads((reseeded / "manifest.json").read_text())
    m["root_seed"] = m["request"]["seed"] = 7
    (reseeded / "manifest.json").write_text(json.dumps(m))
    assert "cannot be paired" in _bad(str(run40), str(reseeded), "--out", str(tmp_path / "r1"))
    # the same trials twice: ambiguous
    copy = tmp_path / "copy"
    shutil.copytree(run40, copy)
    assert "finished in both" in _bad(str(run40), str(copy), "--out", str(tmp_path / "r2"))
    assert "given twice" in _bad(str(run40), str(run40), "--out", str(tmp_path / "r3"))
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()
    # a run whose trials all failed has nothing to report
    dead = tmp_path / "dead"
    shutil.copytree(run40, dead)
    _rewrite(dead, "trials", lambda t: t.set_column(t.schema.get_field_index("status"), "status",
                                                     pc.cast(pc.replace_substring(t.column("status"), "done",
                                                                                  "failed"), pa.string())))
    assert "no finished trial" in _bad(str(dead), "--out", str(tmp_path / "r4"))


def test_bad_figure_sizes_are_one_line(tiny_runs, tmp_path):
    run40, _ = tiny_runs
    assert "--figure-width must be in [1, 40] inches" in _bad(str(run40), "--figure-width", "0",
                                                               "--out", str(tmp_path / "r"))
    assert "--font-size" in _bad(str(run40), "--font-size", "100", "--out", str(tmp_path / "r"))
    assert "Invalid value for '--font-size'" in _bad(str(run40), "--font-size", "x", "--out", str(tmp_path / "r"))
    assert not (tmp_path / "r").exists()


def test_the_reference_of_the_paired_comparisons_is_chosen(tiny_runs, tmp_path):
    run40, _ = tiny_runs
    data = R.load_runs([run40])
    assert data.reference() == "em" and data.reference("nearest") == "nearest"
    pairs, _ = R.paired_all(data, data.reference("nearest"))
    assert {p.policy for p in pairs} == {"random", "em"} and {p.reference for p in pairs} == {"nearest"}
    out = tmp_path / "tables"
    out.mkdir()
    R.write_tables(data, R.summarize(data), pairs, [], out, [], reference="nearest")
    assert "Paired differences against nearest (policy − nearest" in (out / "summary.md").read_text()
    assert {r["reference"] for r in _csv(out / "paired.csv")} == {"nearest"}
    assert "--reference telepathy: no finished trial of 'telepathy'" in _bad(
        str(run40), "--reference", "telepathy", "--out", str(tmp_path / "r"))
    assert not (tmp_path / "r").exists()
    # without EM the first policy is the reference
    assert R.load_runs([tiny_runs[1]]).reference() == "nearest"


def test_a_policy_that_read_the_simulator_is_marked(tiny_runs, tmp_path):
    run40, _ = tiny_runs
    marked = tmp_path / "marked"
    shutil.copytree(run40, marked)
    m = json.loads((marked / "manifest.json").read_text())
    assert m["policies"]["em"]["simulator"] is False  # the paper profile's EM predicts from the belief
    m["policies"]["em"]["simulator"] = True
    (marked / "manifest.json").write_text(json.dumps(m))
    data = R.load_runs([marked])
    assert data.simulator == {"em"} and data.label("em") == "em [sim]" and data.label("nearest") == "nearest"
    _, _ = _stats([marked], tmp_path / "t")
    text = (tmp_path / "t" / "summary.md").read_text()
    assert "| em [sim] |" in text and "[sim]: em read the true simulator" in text
    assert R.load_runs([run40]).simulator == frozenset()


def test_runs_of_other_worlds_or_other_policy_settings_name_the_field(tiny_runs, tmp_path):
    run40, _ = tiny_runs
    ranged = tmp_path / "ranged"
    shutil.copytree(run40, ranged)
    m = json.loads((ranged / "manifest.json").read_text())
    m["config"]["40"]["sensor"]["max_range"] = 8.0
    (ranged / "manifest.json").write_text(json.dumps(m))
    msg = _bad(str(run40), str(ranged), "--out", str(tmp_path / "r1"))
    assert "ran different 40 m worlds (config.sensor.max_range: 5.0 in tiny40, 8.0 in ranged)" in msg
    # the same policy name built with other arguments in the two runs
    other = tmp_path / "other"
    shutil.copytree(run40, other)
    m = json.loads((other / "manifest.json").read_text())
    m["request"]["policy_definitions"] = {"em": {"factory": "em", "args": {"alpha_start": 3}}}
    for e in m["trials"]:
        e["trial"] += 10  # other trial indices, so only the settings clash
    (other / "manifest.json").write_text(json.dumps(m))
    _rewrite(other, "trials", lambda t: t.set_column(t.schema.get_field_index("trial"), "trial",
                                                     pc.add(t.column("trial"), 10)))
    msg = _bad(str(run40), str(other), "--out", str(tmp_path / "r2"))
    assert "ran policy 'em' with different settings (args.alpha_start differs)" in msg


def test_trials_an_interrupted_run_has_not_run_are_one_note_per_size_and_policy(tiny_runs, tmp_path):
    run40, _ = tiny_runs
    cut = tmp_path / "cut"
    shutil.copytree(run40, cut)
    _rewrite(cut, "trials", lambda t: t.set_column(
        t.schema.get_field_index("status"), "status",
        pa.array([("pending" if (p == "random") else s) for p, s in
                  zip(t.column("policy").to_pylist(), t.column("status").to_pylist())])))
    data = R.load_runs([cut])
    assert "40 m random: trials 0-1 not run yet (the run was interrupted); left out" in data.notes
    assert not any("random" in n and "pending" in n for n in data.notes)
    assert R.ranges([5, 0, 1, 2, 9, 10]) == "0-2,5,9-10"


def test_the_equivalence_margin_reaches_paired_csv_and_summary_md(tiny_runs, tmp_path):
    run40, _ = tiny_runs
    data = R.load_runs([run40])
    pairs, _ = R.paired_all(data, margin=0.3)
    out = tmp_path / "tables"
    out.mkdir()
    R.write_tables(data, R.summarize(data), pairs, [], out, [])
    rows = _csv(out / "paired.csv")
    assert {r["quantity"] for r in rows} == set(R.PAIRED) and "distance" in R.PAIRED
    trials = pq.read_table(run40 / "trials.parquet").to_pylist()
    em = np.mean([t["distance"] for t in trials if t["policy"] == "em"])
    near = [r for r in rows if r["policy"] == "nearest" and r["quantity"] == "distance"][0]
    assert float(near["margin"]) == 0.3 and float(near["margin_abs"]) == pytest.approx(0.3 * em, rel=1e-12)
    assert {r["verdict"] for r in rows} <= set(R.VERDICTS)
    md = (out / "summary.md").read_text()
    assert "TOST" in md and "± 30 % of em's mean" in md and f"| {near['verdict']} |" in md
    assert "--margin must be in (0, 1]" in _bad(str(run40), "--margin", "0", "--out", str(tmp_path / "r"))
    assert "--margin must be in (0, 1]" in _bad(str(run40), "--margin", "1.5", "--out", str(tmp_path / "r"))
    assert not (tmp_path / "r").exists()
