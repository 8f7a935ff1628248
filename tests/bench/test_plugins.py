"""Policies from plugins: entry points of installed packages, checked names, no silent override,
and where each policy came from (listed by `policies`, recorded in the manifest)."""

from __future__ import annotations

import json
import os
import sys
import textwrap
from pathlib import Path

import pytest

from explore import registry
from explore.policies import NearestFrontier
from tests.bench.harness_helpers import invoke
from tests.bench.test_plugin_faults import check_listing


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    """A package 'toyplugin' 0.3.1 with an explore_bench.policies entry point, installed on sys.path
    the way pip leaves one (a module and its .dist-info with entry_points.txt)."""
    (tmp_path / "toyplugin.py").write_text(textwrap.dedent('''
        from explore.policies import NearestFrontier

        class Toy(NearestFrontier):
            name = "toy"

            def decide(self, state):
                assert (state.simulator is not None) == self.uses_simulator
                return super().decide(state)

        def factory(cfg, rng, peek=False):
            if not isinstance(peek, bool):
                raise ValueError(f"peek must be true or false, got {peek!r}")
            toy = Toy(cfg, rng)
            toy.uses_simulator = peek
            return toy
    '''))
    info = tmp_path / "toyplugin-0.3.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toyplugin\nVersion: 0.3.1\n")
    (info / "entry_points.txt").write_text("[explore_bench.policies]\ntoy = toyplugin:factory\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    yield tmp_path
    registry.unregister("toy")
    sys.modules.pop("toyplugin", None)
    from bench import worker

    worker._LOADED.discard("ep:toy")


def test_an_entry_point_plugin_is_listed_runs_and_is_recorded(installed_plugin, tmp_path):
    listed = invoke("policies")
    assert listed.exit_code == 0, listed.stderr
    check_listing(listed.stdout, {"toy": "plugin toyplugin:factory (toyplugin 0.3.1)"})  # any plugin beside it
    run = invoke("run", "--trials", "1", "--policies", "toy,toy-peek,nearest", "--no-record", "--out",
                 str(tmp_path / "o"), "--name", "r", "--executor", "local", "--workers", "2",  # workers find it too
                 "--policy-alias", "toy-peek=toy", "--policy-arg", "toy-peek.peek=true")
    assert run.exit_code == 0, run.stderr
    m = json.loads((tmp_path / "o" / "r" / "manifest.json").read_text())
    toy = {"kind": "plugin", "module": "toyplugin:factory", "distribution": "toyplugin", "version": "0.3.1"}
    assert m["policies"] == m["sessions"][-1]["policies"]
    codes = {p: d.pop("code") for p, d in m["policies"].items()}  # the code fingerprints (tests/bench/test_faults.py)
    assert codes["toy"] == codes["toy-peek"] and codes["toy"]["sha256"] and codes["nearest"]["sha256"]
    assert m["policies"] == {
        "nearest": {"kind": "built-in", "simulator": False},
        "toy": {**toy, "simulator": False},
        "toy-peek": {**toy, "factory": "toy", "args": {"peek": True}, "simulator": True}}
    assert m["request"]["policy_definitions"] == {"toy-peek": {"factory": "toy", "args": {"peek": True}}}
    assert {e["status"] for e in m["trials"]} == {"done"}
    assert "--policy-alias toy-peek=toy --policy-arg toy-peek.peek=true" in m["command"]
    bad = invoke("run", "--trials", "1", "--policies", "toy", "--out", str(tmp_path / "o2"),
                 "--policy-arg", "toy.peek=3")
    assert bad.exit_code == 2 and bad.stderr.strip() == ("explore-bench: error: policy 'toy' cannot run: ValueError: "
                                                         "peek must be true or false, got 3")
    assert not (tmp_path / "o2").exists() or not any((tmp_path / "o2").iterdir())


def test_a_broken_entry_point_is_one_line(installed_plugin, tmp_path):
    (installed_plugin / "toyplugin.py").write_text("raise RuntimeError('the plugin is broken')\n")
    run = invoke("run", "--trials", "1", "--policies", "nearest", "--out", str(tmp_path / "o"))
    assert run.exit_code == 2
    assert run.stderr.strip() == ("explore-bench: error: cannot load a plugin: entry point toy = "
                                  "'toyplugin:factory': RuntimeError: the plugin is broken")
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
    assert invoke("policies").exit_code == 2


def test_names_are_checked_and_a_taken_name_is_not_replaced_silently():
    for bad in ("Toy", "a b", "../x", "", "x" * 41, "-x"):
        with pytest.raises(ValueError, match="must be 1-40 lowercase letters"):
            registry.register(bad, NearestFrontier)
    with pytest.raises(ValueError, match="'em' is already registered \\(built-in\\)"):
        registry.register("em", NearestFrontier)
    registry.register("mine", NearestFrontier, source={"kind": "plugin", "module": "tests"})
    try:
        with pytest.raises(ValueError, match="'mine' is already registered"):
            registry.register("mine", NearestFrontier)
        registry.register("mine", NearestFrontier, replace=True)
        assert registry.policy_source("mine")["kind"] == "plugin"
    finally:
        registry.unregister("mine")
    assert registry.policy_source("em") == {"kind": "built-in"}


WORKER_PLUGIN = '''
import multiprocessing, os, sys
from explore.policies import NearestFrontier
from explore.registry import register

if multiprocessing.parent_process() is not None and os.environ.get("WPLUG") == "import":
    raise RuntimeError("wplug cannot be imported in a worker")


class Exiting(NearestFrontier):
    name = "exiting"

    def decide(self, state):
        sys.exit(3)


register("exiting", lambda cfg, rng, **kw: Exiting(cfg, rng))
'''


@pytest.mark.parametrize("mode, executor", [("import", "local"), ("exit", "local"), ("exit", "serial")])
def test_a_plugin_that_fails_in_workers_or_exits_shows_its_own_error(tmp_path, monkeypatch, mode, executor):
    """A plugin that imports in the driver but not in a worker, or a policy calling sys.exit, fails
    its trials with its own reason (exit 1, the other trials' results kept), never "BrokenProcessPool"
    and never a silent exit with the plugin's code."""
    import subprocess

    (tmp_path / "wplug.py").write_text(WORKER_PLUGIN)
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}:{repo}", EXPLORE_BENCH_PLUGINS="wplug", WPLUG=mode,
               OPENBLAS_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "run", "--trials", "1", "--policies",
                           "exiting,nearest", "--no-record", "--executor", executor, "--workers", "1",
                           "--out", str(tmp_path / "o"), "--name", "r"], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 1, proc.stderr
    m = json.loads((tmp_path / "o" / "r" / "manifest.json").read_text())
    errors = {e["policy"]: e.get("error") for e in m["trials"]}
    assert "BrokenProcessPool" not in proc.stderr and "Traceback" not in proc.stderr
    if mode == "import":
        assert all("RuntimeError: wplug cannot be imported in a worker" in e for e in errors.values()), errors
    else:
        assert errors == {"exiting": "SystemExit: sys.exit(3) was called", "nearest": None}
        assert "failed: 40m/trial0/exiting: SystemExit: sys.exit(3) was called" in proc.stderr


@pytest.mark.parametrize("entry, module, message", [
    ("toy = missingmod:factory", None, "entry point toy = 'missingmod:factory': ModuleNotFoundError: No module named "
                                       "'missingmod'"),
    ("toy = toyplugin:nofactory", "x = 1\n", "entry point toy = 'toyplugin:nofactory': AttributeError"),
    ("em = toyplugin:factory", "def factory(cfg, rng):\n    pass\n",
     "entry point em = 'toyplugin:factory': policy 'em' is already registered (built-in)"),
    ("Toy = toyplugin:factory", "def factory(cfg, rng):\n    pass\n", "policy name 'Toy' must be 1-40 lowercase"),
    ("toy = toyplugin:factory", "import sys\nsys.exit(4)\n",
     "entry point toy = 'toyplugin:factory': SystemExit: sys.exit(4) was called"),
])
def test_bad_entry_points_are_one_line_and_nothing_is_written(installed_plugin, tmp_path, entry, module, message):
    info = installed_plugin / "toyplugin-0.3.1.dist-info"
    (info / "entry_points.txt").write_text(f"[explore_bench.policies]\n{entry}\n")
    if module is not None:
        (installed_plugin / "toyplugin.py").write_text(module)
    run = invoke("run", "--trials", "1", "--policies", "nearest", "--out", str(tmp_path / "o"))
    assert run.exit_code == 2, (run.stdout, run.stderr)
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("explore-bench: error: cannot load a plugin: "), run.stderr
    assert message in lines[0]
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
    assert registry.policy_source("em") == {"kind": "built-in"}
