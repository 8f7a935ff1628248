"""A plugin for the ``run --live`` tests: importing it registers the policy "slow", the nearest
frontier policy that sleeps ``$SLOW_POLICY_SLEEP_S`` seconds (default 0.5) before each decision, so
that a short trial lasts long enough to be watched while it runs. Named in $EXPLORE_BENCH_PLUGINS
(the repository root on PYTHONPATH), as tests/bench/flaky_policy.py is."""

from __future__ import annotations

import os
import time

from explore.policies import NearestFrontier
from explore.registry import register

NAME = "slow"
SLEEP_ENV = "SLOW_POLICY_SLEEP_S"


class SlowNearest(NearestFrontier):
    name = NAME

    def decide(self, state):
        time.sleep(float(os.environ.get(SLEEP_ENV, "0.5")))
        return super().decide(state)


register(NAME, SlowNearest)
