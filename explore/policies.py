"""The Policy protocol and the baseline policies (docs/algorithm.md §9).

A policy sees the whole decision state and returns the chosen candidate and one score per
candidate. It owns a ``numpy.random.Generator`` for any randomness of its own. EM and GCN fit the
same protocol; ``explore.registry`` maps names to factories.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from explore.config import Config

if TYPE_CHECKING:  # the state's types; not imported at run time, so the registry loads no gtsam or numba
    from explore.frontiers import Candidates
    from explore.geometry import Grid
    from explore.robot import Simulator
    from explore.slam import Marginals, Slam
    from explore.virtual_map import VirtualMap


@dataclass(frozen=True)
class DecisionState:
    """What a policy may look at. ``simulator`` is the ground truth: only the oracle EM teacher
    (the lab code's forward simulation, quirk Q4) reads it."""

    cfg: Config
    grid: Grid
    step: int
    slam: Slam
    marginals: Marginals
    vmap: VirtualMap
    candidates: Candidates
    simulator: Simulator


@dataclass(frozen=True)
class Decision:
    """choice: index into the candidates; scores (K,) one per candidate (higher is better);
    goal (2,) where to go (the chosen candidate's cell centre unless the policy picked a frontier
    cell outside the reduced set); extras: further per-candidate arrays for the record; timings:
    named parts of the decision's wall time, seconds (e.g. the GCN's graph build and forward pass)."""

    choice: int
    scores: np.ndarray
    goal: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


class Policy(Protocol):
    name: str

    def decide(self, state: DecisionState) -> Decision: ...


class NearestFrontier:
    """Go to the frontier cell nearest the estimated robot position (candidate 0)."""

    name = "nearest"

    def __init__(self, cfg: Config, rng: np.random.Generator) -> None:
        self.cfg = cfg

    def decide(self, state: DecisionState) -> Decision:
        pos = state.candidates.positions
        dist = np.hypot(*(pos - state.slam.pose[:2]).T)
        choice = int(np.argmin(dist))
        return Decision(choice, -dist, pos[choice].copy())


class RandomFrontier:
    """Uniform among the candidates (or, with ``frontier.random_from_all_cells``, among every
    frontier cell inside E)."""

    name = "random"

    def __init__(self, cfg: Config, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng

    def decide(self, state: DecisionState) -> Decision:
        cand = state.candidates
        k = len(cand)
        scores = np.full(k, 1.0 / k)
        if self.cfg.frontier.random_from_all_cells:
            cell = int(cand.all_cells[self.rng.integers(cand.all_cells.size)])
            goal = state.grid.centres[cell].copy()
            hit = np.flatnonzero(cand.cells == cell)
            return Decision(int(hit[0]) if hit.size else -1, scores, goal)
        choice = int(self.rng.integers(k))
        return Decision(choice, scores, cand.positions[choice].copy())
