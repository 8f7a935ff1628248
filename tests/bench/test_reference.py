"""Reference results (bench/reference.py): a 2-trial reference built from a real run, a plugin
policy run on its worlds and paired against it, changed conditions refused, tampering caught
(by the checksums, and by the spot-check when the checksums were made to fit)."""

from __future__ import annotations

import csv
import json
import math
import shutil
import sys
import textwrap
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from bench import reference
from bench.report import build_report
from explore import registry
from tests.bench.harness_helpers import invoke

RUN = ["run", "--trials", "2", "--policies", "nearest,random", "--map-sizes", "40", "--no-record",
       "--executor", "serial"]


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> tuple[Path, Path]:
    """(the run folder, the reference "t1" built from it through the CLI)."""
    tmp = tmp_path_factory.mktemp("ref")
    run = invoke(*RUN, "--out", str(tmp / "rec"), "--name", "base")
    assert run.exit_code == 0, run.stderr
    built = invoke("reference", "build", str(run.path), "--name", "t1", "--out", str(tmp / "refs"))
    assert built.exit_code == 0, built.stderr
    assert "reference t1:" in built.stdout and "paper: seed 0, 2 trials x 40 m x nearest,random" in built.stdout
    return run.path, tmp / "refs" / "t1"


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """A user's policy "mine" from a plugin module named in $EXPLORE_BENCH_PLUGINS: the nearest
    frontier, with a detour to the second-nearest candidate every third decision."""
    (tmp_path / "mineplug.py").write_text(textwrap.dedent('''
        import numpy as np

        from explore import registry
        from explore.policies import Decision


        class Mine:
            """The nearest frontier, but every third decision the second nearest."""

            name = "mine"

            def __init__(self, cfg, rng):
                self.calls = 0

            def decide(self, state):
                pos = state.candidates.positions
                dist = np.hypot(*(pos - state.slam.pose[:2]).T)
                order = np.argsort(dist, kind="stable")
                self.calls += 1
                choice = int(order[1] if self.calls % 3 == 0 and len(order) > 1 else order[0])
                return Decision(choice, -dist, pos[choice].copy())


        registry.register("mine", lambda cfg, rng: Mine(cfg, rng))
    '''))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("EXPLORE_BENCH_PLUGINS", "mineplug")
    yield
    registry.unregister("mine")
    sys.modules.pop("mineplug", None)


def _copy(ref: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "refs" / ref.name
    shutil.copytree(ref, dst)
    return dst


def test_the_reference_is_compact_signed_and_carries_its_conditions(made):
    run, ref = made
    meta = json.loads((ref / "reference.json").read_text())
    info = meta["profiles"]["paper"]
    assert (meta["format"], meta["name"], meta["version"]) == (reference.FORMAT, "t1", "0.1.0")
    from bench.files import core_fingerprint
    from explore import CORE_VERSION

    assert meta["core"] == {"version": CORE_VERSION, "fingerprint": core_fingerprint()}
    assert (info["root_seed"], info["trials"], info["map_sizes"], info["policies"]) == \
        (0, 2, [40.0], {"40": ["nearest", "random"]})
    manifest = json.loads((run / "manifest.json").read_text())
    assert info["config"] == manifest["config"]                      # the resolved config per map size
    assert meta["commit"] and meta["commit"].split()[0] in manifest["versions"]["project"]
    assert set(info["files"]) == set(reference.FILES) and info["bytes"] < 60_000
    loaded = reference.load_reference(str(ref))
    assert loaded.part(None).trials == 2 and loaded.part("paper").sizes == [40.0]
    with pytest.raises(reference.ReferenceError, match="no lab results"):
        loaded.part("lab")


def test_a_report_from_the_reference_has_the_numbers_of_the_full_run(made, tmp_path):
    """The compact form against the run it was made from: every summary number the same (the
    decision times to float32)."""
    run, ref = made
    full = build_report([run], tmp_path / "full", rrd=False)
    compact = build_report([ref / "t1-paper"], tmp_path / "compact", rrd=False)
    _same_summary(full.rows, compact.rows)


@pytest.mark.slow  # whole commands in fresh interpreters (10-15 s): CI's second part
def test_thinned_steps_keep_every_summary_number(made, tmp_path, monkeypatch):
    """With a few rows per trial (as a 100 m trial of thousands of steps keeps 200), the summary is
    still the full run's: the to-target step is kept and the finals come from the trials table."""
    run, _ = made
    monkeypatch.setattr(reference, "ROWS_PER_TRIAL", 7)
    built = reference.build_reference(reference.ReferenceRequest((run,), "thin", tmp_path / "refs"))
    part = built.part("paper")
    steps = pq.read_table(part.path / "steps.parquet")
    n_trials = 4
    assert steps.num_rows <= n_trials * (7 + 2)
    full = build_report([run], tmp_path / "full", rrd=False)
    compact = build_report([part.path], tmp_path / "compact", rrd=False)
    _same_summary(full.rows, compact.rows)


def _same_summary(full, compact) -> None:
    assert [(r.map_size, r.policy, r.n_done) for r in full] == [(r.map_size, r.policy, r.n_done) for r in compact]
    for a, b in zip(full, compact):
        for q, st in a.stats.items():
            if q == "decision_time_mean_s":
                assert st[0] == pytest.approx(b.stats[q][0], rel=1e-6)
            else:
                assert st == b.stats[q], (a.policy, q)
        assert a.decision_median_s == pytest.approx(b.decision_median_s, rel=1e-6)
        assert a.n_decisions == b.n_decisions and a.reached == b.reached


def test_a_plugin_policy_is_paired_against_every_reference_policy(made, plugin, tmp_path):
    _, ref = made
    out = tmp_path / "rec"
    r = invoke("run", "--policies", "mine", "--reference-results", str(ref), "--no-record", "--executor", "serial",
               "--out", str(out), "--name", "mine")
    assert r.exit_code == 0, r.stderr
    assert "spot-check passed: 2 trials per map size of nearest" in r.stderr
    man = json.loads((out / "mine" / "manifest.json").read_text())
    assert (man["request"]["trials"], man["request"]["map_sizes"], man["request"]["seed"],
            man["request"]["policies"]) == (2, [40.0], 0, ["mine"])          # only the user's policy ran
    assert "40 m mine - nearest (2 pairs)" in r.stdout and "40 m mine - random (2 pairs)" in r.stdout
    report = out / "mine" / "report"
    with open(report / "paired_reference.csv") as f:
        rows = list(csv.DictReader(f))
    pairs = {(row["policy"], row["reference"], row["quantity"]): row for row in rows}
    assert {k[1] for k in pairs} == {"nearest", "random"}
    # the pairs are by trial index with the reference's stored values
    ref_trials = pq.read_table(ref / "t1-paper" / "trials.parquet").to_pylist()
    mine_trials = pq.read_table(out / "mine" / "trials.parquet").to_pylist()
    for other in ("nearest", "random"):
        want = [m["distance"] - t["distance"] for m in mine_trials for t in ref_trials
                if t["policy"] == other and t["trial"] == m["trial"]]
        row = pairs[("mine", other, "distance")]
        assert int(row["n_pairs"]) == 2
        assert float(row["mean_difference"]) == pytest.approx(sum(want) / 2, rel=1e-12)
    # the report reads both, as if all had run together
    summary = (report / "summary.csv").read_text()
    for pol in ("mine", "nearest", "random"):
        assert f"40,{pol},final_landmark_uncertainty,2," in summary
    assert json.loads((report / "reference.json").read_text())["name"] == "t1"


@pytest.mark.parametrize("args, message", [
    (["--set", "sensor.max_range=8"], "config of 40 m: sensor.max_range: 5.0 in the reference t1, 8.0 asked"),
    (["--seed", "1"], "--seed 1: the reference t1 was run with root seed 0"),
    (["--trials", "3"], "--trials 3: the reference t1 has 2 trials per map size"),
    (["--map-sizes", "40,60"], "--map-sizes 40,60: the reference t1 has 40 m"),
    (["--profile", "lab"], "--profile lab: the reference t1 has no lab results"),
    (["--policies", "nearest"], "policy nearest: the reference t1 has results of nearest already"),
])
def test_a_changed_condition_is_refused_naming_the_field(made, tmp_path, args, message):
    _, ref = made
    base = [] if "--policies" in args else ["--policies", "em"]
    out = tmp_path / "rec"
    r = invoke("run", *base, *args, "--reference-results", str(ref), "--no-record", "--out", str(out))
    assert r.exit_code == 2, (r.stdout, r.stderr)
    assert message in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists() or not any(out.iterdir())        # nothing written


def test_another_science_core_version_is_refused(made, tmp_path, monkeypatch):
    _, ref = made
    import explore

    monkeypatch.setattr(explore, "CORE_VERSION", explore.CORE_VERSION + 1)
    r = invoke("run", "--policies", "em", "--reference-results", str(ref), "--no-record", "--out", str(tmp_path))
    assert r.exit_code == 2
    assert "science core version: 1 in the reference t1, 2 here" in r.stderr


def test_an_unknown_reference_and_a_changed_file_are_refused(made, tmp_path):
    _, ref = made
    r = invoke("run", "--policies", "em", "--reference-results", "no-such-ref", "--out", str(tmp_path))
    assert r.exit_code == 2 and "--reference-results no-such-ref: no such reference" in r.stderr
    bad = _copy(ref, tmp_path)
    t = pq.read_table(bad / "t1-paper" / "trials.parquet")
    pq.write_table(t.slice(0, 3), bad / "t1-paper" / "trials.parquet")
    r = invoke("run", "--policies", "em", "--reference-results", str(bad), "--out", str(tmp_path / "o"))
    assert r.exit_code == 2
    assert "reference t1: t1-paper/trials.parquet does not match its SHA-256" in r.stderr
    meta = json.loads((bad / "reference.json").read_text())
    meta["profiles"]["paper"]["root_seed"] = 1
    (bad / "reference.json").write_text(json.dumps(meta))
    r = invoke("reference", "show", str(bad))
    assert r.exit_code == 2 and "reference.json does not match its SHA-256" in r.stderr
    r = invoke("reference", "build", str(ref / "t1-paper"), "--name", "t1", "--out", str(ref.parent))
    assert r.exit_code == 2 and "exists already" in r.stderr


def test_a_tampered_stored_trial_is_caught_by_the_spot_check(made, tmp_path):
    """A stored nearest trial changed in its last digits and the checksums made to fit (as a
    reference made on a machine with other numerics would look): the rerun catches it."""
    _, ref = made
    bad = _copy(ref, tmp_path)
    path = bad / "t1-paper" / "trials.parquet"
    t = pq.read_table(path)
    hit = pc.and_(pc.equal(t["policy"], "nearest"), pc.equal(t["trial"], 1))
    col = t["final_max_pose_uncertainty"].to_numpy().copy()
    old = float(col[hit.to_numpy(zero_copy_only=False)][0])
    col[hit.to_numpy(zero_copy_only=False)] *= 1 + 1e-5
    t = t.set_column(t.schema.get_field_index("final_max_pose_uncertainty"), "final_max_pose_uncertainty",
                     pa.array(col))
    pq.write_table(t, path)
    reference.sign(bad)
    assert reference.load_reference(str(bad))              # the checksums fit
    out = tmp_path / "rec"
    r = invoke("run", "--policies", "em", "--reference-results", str(bad), "--no-record", "--executor", "serial",
               "--out", str(out))
    assert r.exit_code == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert "spot-check failed: 40 m trial 1 nearest: final_max_pose_uncertainty" in line
    assert f"{float(col[hit.to_numpy(zero_copy_only=False)][0])!r} in the reference, {old!r} here" in line
    assert not out.exists() or not any(out.iterdir())
    assert math.isfinite(old)
