"""Issue 27, plugin faults: a policy's Decision is checked (case 7), and the tests of the
``policies`` listing hold whatever plugins are installed (point 4)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from explore.policies import Decision, InvalidDecision, check_decision

REPO = Path(__file__).resolve().parents[2]

BAD_DECISIONS = '''
import numpy as np
from explore.policies import Decision, NearestFrontier
from explore.registry import register


def bad(name, change):
    class Bad(NearestFrontier):
        def decide(self, state):
            d = super().decide(state)
            return change(d, len(state.candidates))
    Bad.name = name
    register(name, lambda cfg, rng: Bad(cfg, rng))


bad("choice-high", lambda d, k: Decision(999, d.scores, d.goal))
bad("choice-low", lambda d, k: Decision(-7, d.scores, d.goal))
bad("nan-scores", lambda d, k: Decision(d.choice, np.full(k, np.nan), d.goal))
bad("inf-scores", lambda d, k: Decision(d.choice, np.where(np.arange(k) == 0, np.inf, 0.0), d.goal))
bad("more-scores", lambda d, k: Decision(d.choice, np.zeros(k + 5), d.goal))
bad("not-decision", lambda d, k: (d.choice, d.scores))
'''


def test_bad_decisions_of_real_plugins_fail_their_trials_naming_the_policy(tmp_path):
    """case 7: choice 999 or -7, NaN/inf scores, more scores than candidates were stored as normal."""
    (tmp_path / "baddecide.py").write_text(BAD_DECISIONS)
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}:{REPO}", EXPLORE_BENCH_PLUGINS="baddecide",
               OPENBLAS_NUM_THREADS="1")
    bad = ["choice-high", "choice-low", "nan-scores", "inf-scores", "more-scores", "not-decision"]
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "run", "--trials", "1", "--policies",
                           ",".join([*bad, "nearest"]), "--no-record", "--executor", "serial",
                           "--out", str(tmp_path / "o"), "--name", "r"], env=env, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 1, proc.stderr
    m = json.loads((tmp_path / "o" / "r" / "manifest.json").read_text())
    errors = {e["policy"]: e.get("error") for e in m["trials"]}
    status = {e["policy"]: e["status"] for e in m["trials"]}
    assert status == {**{p: "failed" for p in bad}, "nearest": "done"}
    expected = {
        "choice-high": "choice 999 is not a candidate",
        "choice-low": "choice -7 is not a candidate",
        "nan-scores": "scores hold NaN",
        "inf-scores": "scores hold inf",
        "more-scores": "scores have shape",
        "not-decision": "tuple instead of an explore.policies.Decision",
    }
    for p, what in expected.items():
        assert errors[p].startswith(f"InvalidDecision: policy '{p}' returned an invalid decision: "), errors[p]
        assert what in errors[p], errors[p]
    assert "Traceback" not in proc.stderr


def test_check_decision_takes_what_the_built_in_policies_return():
    k = 3
    good = Decision(np.int64(2), np.array([0.1, 0.5, 1.0]), np.array([1.0, 2.0]))
    check_decision(good, k, "p")
    check_decision(Decision(-1, np.full(k, 1 / k), np.zeros(2)), k, "random")  # a cell outside the set
    for bad, what in ((Decision(3, np.zeros(k), np.zeros(2)), "choice 3"),
                      (Decision(True, np.zeros(k), np.zeros(2)), "not an integer"),
                      (Decision(1.0, np.zeros(k), np.zeros(2)), "not an integer"),  # type: ignore[arg-type]
                      (Decision(0, np.zeros(k - 1), np.zeros(2)), "shape (2,), expected (3,)"),
                      (Decision(0, np.array(["a", "b", "c"]), np.zeros(2)), "scores are not numbers"),
                      (Decision(0, np.zeros(k), np.array([np.nan, 0.0])), "goal is not finite"),
                      (Decision(0, np.zeros(k), np.zeros(3)), "goal has shape (3,)")):
        with pytest.raises(InvalidDecision, match="policy 'p' returned an invalid decision") as info:
            check_decision(bad, k, "p")
        assert what in str(info.value)


LONG_NAME = "averyverylongpluginname"


def _install(folder: Path, dist: str, name: str, target: str) -> None:
    """A package ``dist`` 1.0 with one explore_bench.policies entry point, laid out as pip leaves one."""
    (folder / f"{dist}.py").write_text(textwrap.dedent('''
        from explore.policies import NearestFrontier

        def factory(cfg, rng):
            return NearestFrontier(cfg, rng)
    '''))
    info = folder / f"{dist}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[explore_bench.policies]\n{name} = {target}\n")


def check_listing(stdout: str, expected: dict[str, str]) -> None:
    """The ``policies`` listing: one line per policy, a name and its source in two columns aligned on
    the longest name (whatever it is), every built-in listed; ``expected`` maps names to the start of
    their sources."""
    from explore.registry import _BUILT_IN

    lines = stdout.splitlines()
    rows = dict(line.split(None, 1) for line in lines)
    assert len(rows) == len(lines)
    width = max(len(n) for n in rows)
    assert all(line[width:width + 2] == "  " and line[width + 2] != " " for line in lines), stdout
    for name in ("nearest", "random", "em", "gcn", "gnn"):
        assert rows[name] == "built-in", stdout
    for name, source in expected.items():
        assert rows[name].startswith(source), stdout
    assert _BUILT_IN <= set(rows)  # (this process may hold policies other tests registered)


def test_the_listing_checks_hold_with_a_long_named_plugin_installed(tmp_path):
    """point 4: with a plugin of an 8+ character name installed the listing's padding changed and
    test_plugins' hard-coded "toy      plugin ..." failed. The listing, in a process that sees the
    plugin's dist-info and $EXPLORE_BENCH_PLUGINS, passes the same checks as in the test process."""
    _install(tmp_path, "longplug", LONG_NAME, "longplug:factory")
    (tmp_path / "envplug.py").write_text(
        "from explore.policies import NearestFrontier\nfrom explore.registry import register\n"
        "register('an-env-plugin-with-a-long-name', lambda cfg, rng: NearestFrontier(cfg, rng))\n")
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}:{REPO}", EXPLORE_BENCH_PLUGINS="envplug")
    proc = subprocess.run([sys.executable, "-m", "bench.cli", "policies"], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    check_listing(proc.stdout, {LONG_NAME: "plugin longplug:factory (longplug 1.0)",
                                "an-env-plugin-with-a-long-name": "plugin"})
    # and the plugin tests run in a process where the long-named plugin is installed
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-x",
                          str(REPO / "tests" / "bench" / "test_plugins.py"), "-k",
                          "listed_runs_and_is_recorded or broken_entry_point"],
                         env=dict(env, EXPLORE_BENCH_PLUGINS=""), capture_output=True, text=True, timeout=300,
                         cwd=REPO)
    assert run.returncode == 0, run.stdout[-3000:]
    assert "2 passed" in run.stdout, run.stdout[-3000:]
