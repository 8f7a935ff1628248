"""A plugin of hostile policies for the fault tests (named in $EXPLORE_BENCH_PLUGINS; the
repository root on PYTHONPATH). Each is the nearest frontier policy, except that on one trial
(HOSTILE_TRIAL of root seed 0, any map size) its first decision misbehaves:

* ``sleeper``: sleeps in Python (``time.sleep``) for an hour.
* ``spinner``: spins in one C call that never checks for signals (a regular expression with
  catastrophic backtracking: sre holds the GIL and runs for ever).
* ``killer``: ends its worker with ``os._exit(3)`` (``killer_all``: on every trial).
* ``forker``: forks a child that sleeps for an hour (its pid written to $HOSTILE_PIDFILE), then
  decides as usual.
* ``printer``: prints to stdout on every decision.

$HOSTILE_OFF=1 makes them all behave (to show that resume retries a trial).
"""

from __future__ import annotations

import os
import re
import time

import numpy as np

from explore.config import Config
from explore.policies import NearestFrontier
from explore.registry import register
from explore.seeds import TrialSeeds

HOSTILE_TRIAL = 1


class Hostile(NearestFrontier):
    every_trial = False

    def __init__(self, cfg: Config, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
        mine = TrialSeeds(0, cfg.world.map_size, HOSTILE_TRIAL).policy_rng(self.name)
        self.hostile = (self.every_trial or rng.bit_generator.state == mine.bit_generator.state) and not os.environ.get(
            "HOSTILE_OFF")
        self.calls = 0

    def misbehave(self) -> None:
        raise NotImplementedError

    def decide(self, state):
        self.calls += 1
        if self.hostile and self.calls == 1:
            self.misbehave()
        return super().decide(state)


class Sleeper(Hostile):
    name = "sleeper"

    def misbehave(self) -> None:
        time.sleep(3600)


class Spinner(Hostile):
    name = "spinner"

    def misbehave(self) -> None:
        re.match(r"(a+)+$", "a" * 64 + "b")


class Killer(Hostile):
    name = "killer"

    def misbehave(self) -> None:
        os._exit(3)


class KillerAll(Killer):
    name = "killer_all"
    every_trial = True


class Forker(Hostile):
    name = "forker"

    def misbehave(self) -> None:
        pid = os.fork()
        if pid == 0:
            time.sleep(3600)
            os._exit(0)
        with open(os.environ["HOSTILE_PIDFILE"], "a") as f:
            f.write(f"{pid}\n")


class Printer(Hostile):
    name = "printer"
    every_trial = True

    def misbehave(self) -> None:
        pass

    def decide(self, state):
        print("printer: deciding {")  # not JSON, on stdout
        return super().decide(state)


for cls in (Sleeper, Spinner, Killer, KillerAll, Forker, Printer):
    register(cls.name, cls)
