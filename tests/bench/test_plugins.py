"""Policies from plugins: entry points of installed packages, checked names, no silent override,
and where each policy came from (listed by `policies`, recorded in the manifest)."""

from __future__ import annotations

import json
import sys
import textwrap

import pytest

from explore import registry
from explore.policies import NearestFrontier
from tests.bench.harness_helpers import invoke


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    """A package 'toyplugin' 0.3.1 with an explore_bench.policies entry point, installed on sys.path
    the way pip leaves one (a module and its .dist-info with entry_points.txt)."""
    (tmp_path / "toyplugin.py").write_text(textwrap.dedent('''
        from explore.policies import NearestFrontier

        class Toy(NearestFrontier):
            name = "toy"

        def factory(cfg, rng, **kwargs):
            return Toy(cfg, rng)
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
    assert "toy      plugin toyplugin:factory (toyplugin 0.3.1)" in listed.stdout
    assert "nearest  built-in" in listed.stdout
    run = invoke("run", "--trials", "1", "--policies", "toy,nearest", "--no-record", "--out", str(tmp_path / "o"),
                 "--name", "r", "--executor", "local", "--workers", "2")  # spawned workers find it too
    assert run.exit_code == 0, run.stderr
    m = json.loads((tmp_path / "o" / "r" / "manifest.json").read_text())
    assert m["sessions"][-1]["policies"] == {
        "nearest": {"kind": "built-in"},
        "toy": {"kind": "plugin", "module": "toyplugin:factory", "distribution": "toyplugin", "version": "0.3.1"}}
    assert {e["status"] for e in m["trials"]} == {"done"}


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
