"""Bad input: one clear line on stderr, exit code 2, and nothing written (an existing run folder
is left byte for byte as it was)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from tests.bench.harness_helpers import BASE_ARGS, invoke


def _snapshot(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _assert_usage_error(run, *needles: str) -> None:
    assert run.exit_code == 2, (run.stdout, run.stderr)
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1, run.stderr
    assert lines[0].startswith("explore-bench: error: ")
    for n in needles:
        assert n in lines[0], lines[0]
    assert run.stdout == ""


@pytest.mark.parametrize("args, needles", [
    (["--policies", "nearest,telepathy"], ["unknown policy 'telepathy'", "nearest", "random"]),
    (["--policies", "nearest,,random"], ["--policies"]),
    (["--profile", "fancy"], ["Invalid value for '--profile'", "'fancy' is not one of 'paper', 'lab'"]),
    (["--trials", "0"], ["Invalid value for '--trials'", "greater than or equal to 1"]),
    (["--trials", "-3"], ["Invalid value for '--trials'", "greater than or equal to 1"]),
    (["--trials", "two"], ["Invalid value for '--trials'", "valid integer"]),
    (["--map-sizes", "40,0"], ["--map-sizes must be positive, got 0"]),
    (["--map-sizes", "-40"], ["--map-sizes must be positive, got -40"]),
    (["--map-sizes", "forty"], ["--map-sizes must be numbers"]),
    (["--map-sizes", "nan"], ["--map-sizes must be positive"]),
    (["--seed", "-1"], ["Invalid value for '--seed'", "greater than or equal to 0"]),
    (["--workers", "0"], ["Invalid value for '--workers'", "greater than or equal to 1"]),
    (["--executor", "cluster"], ["Invalid value for '--executor'", "'serial', 'local', 'ray'"]),
    (["--name", "../escape"], ["--name must be 1-100 letters"]),
    (["--name", "x" * 101], ["--name must be 1-100 letters"]),
    (["--name", ".hidden"], ["--name must be 1-100 letters"]),
    (["--seed", str(2**63)], ["Invalid value for '--seed'", f"less than or equal to {2**63 - 1}"]),
    (["--trials", "100001"], ["Invalid value for '--trials'", "less than or equal to 100000"]),
    (["--workers", "100000"], ["--workers 100000 is more than 4 per core"]),
    (["--map-sizes", "40,40.0000001"], ["--map-sizes 40.0 and 40.0000001 are too close", "the folder 40m"]),
    (["--map-sizes", "40,40.0004"], ["too close", "a seed tree"]),
    (["--map-sizes", "5000"], ["--map-sizes must be at most 1000 m"]),
    (["--bogus"], ["No such option: --bogus", "explore-bench run --help"]),
    (["--trials"], ["--trials", "requires an argument"]),
])
def test_bad_option(tmp_path, args, needles):
    out = tmp_path / "out"
    run = invoke("run", "--trials", "1", "--out", str(out), *args)
    _assert_usage_error(run, *needles)
    assert not out.exists() or not any(out.iterdir()), "a bad request wrote something"


def test_the_profile_choices_are_the_profiles_of_the_config():
    from bench.cli import EMMode, ExecutorName, Profile
    from bench.executors import EXECUTORS
    from explore.config import PROFILES

    assert [p.value for p in Profile] == list(PROFILES)
    assert [e.value for e in ExecutorName] == list(EXECUTORS)
    assert [m.value for m in EMMode] == ["belief", "oracle"]


def test_usage_errors_of_every_command_are_one_line(tmp_path):
    for args, needle in ((["nope"], "No such command 'nope'"), (["report"], "Missing argument"),
                         (["compare", str(tmp_path)], "Missing argument"),
                         (["view", str(tmp_path)], "holds no recordings"),
                         (["dataset", str(tmp_path / "d"), "--maps", "0"], "--maps must be in [1, 1000000], got 0"),
                         (["dataset", str(tmp_path / "d"), "--seed", str(2**63)], "--seed must be in [0, 2^63)"),
                         (["dataset", str(tmp_path / "d"), "--executor", "grid"], "'serial', 'local', 'ray'"),
                         (["view", str(tmp_path), "--trial", "-1"], "Invalid value for '--trial'"),
                         (["view", str(tmp_path), "--web-port", "70000"], "Invalid value for '--web-port'"),
                         (["train", str(tmp_path)], "is not a dataset folder"),
                         (["policies", "extra"], "unexpected extra argument")):
        run = invoke(*args)
        _assert_usage_error(run, needle)


def test_two_automatic_names_in_the_same_second_never_collide(tmp_path):
    from bench.runner import reserve_default_name

    names = [reserve_default_name(tmp_path) for _ in range(3)]
    assert len(set(names)) == 3 and all((tmp_path / n).is_dir() for n in names)
    assert names[1] == names[0] + "-2" or names[1].rsplit("-", 1)[0] != names[0].rsplit("-", 1)[0]


def test_unwritable_out(tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("a file, not a folder")
    run = invoke("run", "--trials", "1", "--out", str(blocker / "sub"))
    _assert_usage_error(run, "--out", "cannot be written")
    run = invoke("run", "--trials", "1", "--out", str(blocker))
    _assert_usage_error(run, "is not a folder")
    assert blocker.read_text() == "a file, not a folder"


def test_name_holding_a_different_run_is_refused(base_copy):
    """What differs in more than trials, map sizes or policies (those grow the run) is refused."""
    before = _snapshot(base_copy)
    out = str(base_copy.parent)
    for change in (["--seed", "1"], ["--profile", "lab"], ["--set", "sensor.max_range=6"],
                   ["--config", str(_toml(base_copy.parent.parent, "[world]\nborder = 4\n"))],
                   ["--policy-arg", "nearest.x=1"]):
        args = [*BASE_ARGS, "--out", out, "--name", "base"]
        for i in range(0, len(change), 2):
            if change[i] in args:
                args[args.index(change[i]) + 1] = change[i + 1]
            else:
                args += change[i:i + 2]
        run = invoke(*args)
        if change[0] == "--policy-arg":  # refused before the folder is looked at: nearest takes no arguments
            _assert_usage_error(run, "policy 'nearest' cannot run", "takes no arguments, got x")
        else:
            _assert_usage_error(run, "holds a different run", "choose another --name")
    run = invoke(*BASE_ARGS, "--out", out, "--name", "base", "--set", "sensor.max_range=6")
    assert "(config of 40 m: sensor.max_range: 5.0 there, 6.0 asked)" in run.stderr
    assert _snapshot(base_copy) == before


def _toml(folder: Path, text: str) -> Path:
    path = folder / "conditions.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("args, needles", [
    (["--set", "sensor.range=8"], ["unknown config key 'sensor.range'", "max_range"]),
    (["--set", "sensors.max_range=8"], ["unknown config section 'sensors'", "sensor"]),
    (["--set", "sensor.max_range=far"], ["sensor.max_range must be a finite number, got 'far'"]),
    (["--set", "sensor.max_range=-2"], ["sensor.max_range must be a positive number"]),
    (["--set", "termination.max_steps=1.5"], ["termination.max_steps must be an integer"]),
    (["--set", "world.map_size=60"], ["world.map_size cannot be set here", "--map-sizes"]),
    (["--set", "sensor.max_range"], ["--set must look like SECTION.KEY=VALUE"]),
    (["--set", "sensor.max_range=5", "--set", "sensor.max_range=6"], ["--set sensor.max_range is given twice"]),
    (["--policy-arg", "em.alpha=3", "--policies", "em"], ["policy 'em' cannot run", "unknown config key 'em.alpha'"]),
    (["--policy-arg", "em.alpha_start=high", "--policies", "em"], ["em.alpha_start must be a finite number"]),
    (["--policy-arg", "random.p=1", "--policies", "nearest"], ["--policy-arg random.p", "not in this run"]),
    (["--policy-arg", "alpha_start=3"], ["--policy-arg must look like NAME.KEY=VALUE"]),
    (["--policy-alias", "em=nearest"], ["'em' is a registered policy (built-in)"]),
    (["--policy-alias", "Fast=nearest"], ["--policy-alias Fast", "lowercase letters"]),
    (["--policy-alias", "fast=telepathy"], ["unknown policy 'telepathy'"]),
    (["--policy-alias", "fast"], ["--policy-alias must look like ALIAS=POLICY"]),
    (["--policy-alias", "fast=nearest", "--policies", "fast,slow"], ["unknown policy 'slow'", "fast"]),
])
def test_bad_policy_arguments_and_conditions(tmp_path, args, needles):
    run = invoke("run", "--trials", "1", "--out", str(tmp_path / "o"), *args)
    _assert_usage_error(run, *needles)
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


@pytest.mark.parametrize("text, needles", [
    ("[sensor\nmax_range = 8\n", ["is not TOML"]),
    ("max_range = 8\n", ["max_range must be a [section] table"]),
    ("[sensor]\nmax_range = 'far'\n", ["sensor.max_range must be a finite number"]),
    ("[world.inner]\nx = 1\n", ["world.inner is a table"]),
    (None, ["cannot be read"]),
])
def test_bad_config_file(tmp_path, text, needles):
    path = tmp_path / "c.toml"
    if text is not None:
        path.write_text(text)
    run = invoke("run", "--trials", "1", "--out", str(tmp_path / "o"), "--config", str(path))
    _assert_usage_error(run, "--config", *needles)
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_name_holding_other_files_is_refused(tmp_path):
    folder = tmp_path / "out" / "mine"
    folder.mkdir(parents=True)
    (folder / "notes.txt").write_text("not a run")
    before = _snapshot(folder)
    run = invoke("run", "--trials", "1", "--out", str(tmp_path / "out"), "--name", "mine")
    _assert_usage_error(run, "holds no explore-bench run")
    assert _snapshot(folder) == before
    assert sorted(p.name for p in folder.iterdir()) == ["notes.txt"]


class _NeedsWeights:
    """A policy whose construction fails the way a missing weight file does."""

    name = "needs_weights"

    def __init__(self, cfg, rng):
        raise ValueError("weights not found: /nowhere/model.pt")


def test_policy_that_cannot_be_built_is_bad_input(tmp_path, monkeypatch):
    import explore.policies
    import explore.registry

    monkeypatch.setitem(explore.registry._REGISTRY, "needs_weights", _NeedsWeights)
    run = invoke("run", "--trials", "1", "--policies", "nearest,needs_weights", "--out", str(tmp_path / "out"))
    _assert_usage_error(run, "policy 'needs_weights' cannot run: ValueError: weights not found: /nowhere/model.pt")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_default_policies_skip_what_cannot_be_built(tmp_path, monkeypatch):
    import explore.policies
    import explore.registry

    monkeypatch.setattr(explore.registry, "_REGISTRY", {"nearest": explore.policies.NearestFrontier,
                                                        "needs_weights": _NeedsWeights})
    # --policies all: every registered policy (the default list is the paper's, which skips the same way)
    run = invoke("run", "--trials", "1", "--policies", "all", "--out", str(tmp_path), "--name", "d", "--executor",
                 "serial")
    assert run.exit_code == 0, run.stderr
    assert "skipping policy 'needs_weights': ValueError: weights not found" in run.stderr
    import json

    assert json.loads((tmp_path / "d" / "manifest.json").read_text())["request"]["policies"] == ["nearest"]


def test_weights_with_the_default_policies_go_to_the_learned_policy_they_fit(tmp_path):
    """--weights without --policies: a gnn file runs gnn and skips gcn with a note; a file that fits
    no learned policy is bad input, not a run without them."""
    from bench.run_request import RunOptions
    from bench.runner import plan_run

    shipped = Path(__file__).resolve().parents[2] / "explore" / "models" / "gnn_paper.pt"
    plan = plan_run(RunOptions(trials=1, weights=shipped, out=tmp_path / "o", record=False))
    assert "gnn" in plan.request.policies and "gcn" not in plan.request.policies
    assert any(n.startswith("skipping policy 'gcn': WeightsError") for n in plan.notes), plan.notes
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not weights")
    run = invoke("run", "--trials", "1", "--weights", str(junk), "--out", str(tmp_path / "o2"))
    _assert_usage_error(run, "cannot run: WeightsError", "junk.pt")
    assert not (tmp_path / "o2").exists() or not any((tmp_path / "o2").iterdir())
