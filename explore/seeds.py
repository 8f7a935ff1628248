"""The seed tree of a trial (docs/design.md "Determinism and pairing").

One root seed; ``TrialSeeds`` derives, per map size, trial index and world attempt, independent
streams for world, start, motion noise and sensor noise that do not depend on the policy, and a
separate stream per policy name. Light on purpose (numpy only): the harness's specs, the report and
the tools name seeds without loading the SLAM stack.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

#: Seed domains: evaluation trials and the GCN's training maps never share a seed tree.
EVAL, TRAIN = 0, 1


@dataclass(frozen=True)
class TrialSeeds:
    """Seed tree of one (root seed, map size, trial index) in a domain (EVAL or TRAIN)."""

    root: int
    map_size: float
    trial: int
    domain: int = EVAL

    def _seq(self, *key: int) -> np.random.SeedSequence:
        spawn_key = (self.domain, int(round(self.map_size * 1000)), self.trial, *key)
        return np.random.SeedSequence(self.root, spawn_key=spawn_key)

    def streams(self, attempt: int = 0) -> tuple[np.random.Generator, ...]:
        """(world, start, motion, sensor) generators of one world attempt."""
        return tuple(np.random.default_rng(s) for s in self._seq(0, attempt).spawn(4))

    def policy_rng(self, name: str) -> np.random.Generator:
        return np.random.default_rng(self._seq(1, zlib.crc32(name.encode())))
