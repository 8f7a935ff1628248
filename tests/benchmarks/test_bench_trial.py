"""One whole 40 m nearest-frontier trial (``run_trial``: initial scan, every decision and step,
marginals, E-step and metrics at every step)."""

from explore.config import make_config
from explore.episode import run_trial


def test_trial_40m_nearest(calibrated, benchmark):
    cfg = make_config("paper", 40)
    s = calibrated(lambda: run_trial(cfg, 0, 0, "nearest"), rounds=7, map_size=40, policy="nearest", seed=0,
                   trial=0)
    benchmark.extra_info.update(steps=s.steps, decisions=s.decisions)
    assert s.reason == "explored" and s.steps > 50
