"""Issue 27 point 6: a trial that took a recovery path says so. A step whose Cholesky system gtsam
calls indeterminate is redone with QR (explore.slam, issue 17); the trial's row of trials.parquet
(and its manifest entry) holds the step in ``qr_fallback_step`` (-1 when it never happened) and the
recording's log has a WARN line at that step."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from explore.policies import NearestFrontier
from tests.bench.harness_helpers import invoke, verify_rrd

INDETERMINATE = "\nIndeterminate linear system detected while working near variable\n(Symbol: l4)."


class _Indeterminate:
    """The trial's real iSAM2, except that its next update raises the error gtsam raised on 80 m,
    seed 0, trial 12 of gcn."""

    def __init__(self, real):
        self.real = real

    def update(self, *args):
        raise RuntimeError(INDETERMINATE)

    def __getattr__(self, name):
        return getattr(self.real, name)


class _Sabotage(NearestFrontier):
    """The nearest frontier policy that, at its third decision, makes the trial's next iSAM2 update
    fail as an indeterminate Cholesky system does (the real fallback path then runs)."""

    name = "sabotage"

    def __init__(self, cfg, rng):
        super().__init__(cfg, rng)
        self.calls = 0

    def decide(self, state):
        self.calls += 1
        if self.calls == 3:
            state.slam.isam = _Indeterminate(state.slam.isam)
            _Sabotage.fails_at = state.step + 1
        return super().decide(state)


def test_a_qr_fallback_is_in_the_trials_table_the_manifest_and_the_recording(tmp_path, monkeypatch):
    import explore.registry

    monkeypatch.setitem(explore.registry._REGISTRY, "sabotage", _Sabotage)
    run = invoke("run", "--trials", "1", "--policies", "nearest,sabotage", "--out", str(tmp_path), "--name", "q",
                 "--executor", "serial")
    assert run.exit_code == 0, run.stderr
    step = _Sabotage.fails_at
    trials = {r["policy"]: r for r in pq.read_table(tmp_path / "q" / "trials.parquet").to_pylist()}
    assert trials["sabotage"]["status"] == "done" and trials["sabotage"]["steps"] > step
    assert trials["sabotage"]["qr_fallback_step"] == step
    assert trials["nearest"]["qr_fallback_step"] == -1
    m = json.loads((tmp_path / "q" / "manifest.json").read_text())
    assert {e["policy"]: e["qr_fallback_step"] for e in m["trials"]} == {"nearest": -1, "sabotage": step}
    rrd = tmp_path / "q" / "rrd/40m/trial0/sabotage.rrd"
    assert verify_rrd(rrd).returncode == 0
    from rerun.chunk import RrdReader

    texts = [t for c in RrdReader(rrd).stream().filter(content="/log").to_chunks()
             for t in (c.to_record_batch().to_pydict().get("TextLog:text") or [])]
    lines = [s for row in texts for s in row]
    assert any(f"SLAM fallback: iSAM2's Cholesky found the system indeterminate at step {step}" in s
               for s in lines), lines
    nearest = [t for c in RrdReader(tmp_path / "q" / "rrd/40m/trial0/nearest.rrd").stream().filter(
        content="/log").to_chunks() for t in (c.to_record_batch().to_pydict().get("TextLog:text") or [])]
    assert not any("SLAM fallback" in s for row in nearest for s in row)


@pytest.mark.slow
def test_the_real_case_carries_its_fallback_step_in_the_summary():
    """The trial that found the fallback (80 m, seed 0, trial 12 of gcn; 15-40 s on a loaded
    2-core machine): it falls back at step 53 and runs to its end (843 steps). It is driven by the
    gcn weights it was found with (shipped until issue 22 retrained them, kept in tests/data): the
    retrained GCN takes another path on that world, and no trial of the reproduction with it falls
    back."""
    from pathlib import Path

    from explore.config import make_config
    from explore.episode import run_trial

    weights = Path(__file__).resolve().parents[1] / "data" / "gcn_paper_before_issue22.pt"
    s = run_trial(make_config("paper", 80), 0, 12, "gcn", weights=weights)
    assert (s.reason, s.steps, s.qr_fallback_step) == ("explored", 843, 53)
