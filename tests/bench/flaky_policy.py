"""A plugin for the failure-isolation tests: importing it registers the policy "flaky", the nearest
frontier policy except that on one trial (FAILING_TRIAL of root seed ROOT_SEED, any map size) its
second decision raises the error gtsam raises for a singular system. It is named in
$EXPLORE_BENCH_PLUGINS, so spawned workers and Ray workers import it before their first trial
(bench.worker.load_plugins); it must be importable there (the repository root on PYTHONPATH).

The policy knows its trial by its random generator: the episode builds every policy with
``TrialSeeds(root, map size, trial).policy_rng(name)``, so the generator's state names the trial.
"""

from __future__ import annotations

import numpy as np

from explore.config import Config
from explore.policies import NearestFrontier
from explore.registry import register
from explore.seeds import TrialSeeds

NAME = "flaky"
ROOT_SEED = 0
FAILING_TRIAL = 1
ERROR = "Indeterminant linear system"


class FlakyNearest(NearestFrontier):
    name = NAME

    def __init__(self, cfg: Config, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
        mine = TrialSeeds(ROOT_SEED, cfg.world.map_size, FAILING_TRIAL).policy_rng(NAME)
        self.fails = rng.bit_generator.state == mine.bit_generator.state
        self.calls = 0

    def decide(self, state):
        self.calls += 1
        if self.fails and self.calls == 2:
            raise RuntimeError(ERROR)
        return super().decide(state)


register(NAME, FlakyNearest)
