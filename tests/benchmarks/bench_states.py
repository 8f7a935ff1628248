"""Deterministic inputs of the benchmarks: seeded trials driven to a given size, frozen as
snapshots (a decision state with its own SLAM copy, its exploration graph, and the next step).

``drive`` follows exactly the trajectory of ``TrialState.step`` (test_states.py checks it) but
rebuilds the virtual map only at decisions, which is what makes a 2000-pose state take seconds
instead of minutes. (``Slam.step`` keeps the incremental marginals up to date by itself when
nobody asks for them, so the snapshots' marginals are bit for bit those of ``TrialState.step``.)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from explore.config import make_config
from explore.em import copy_simulator
from explore.episode import TrialState, start_trial
from explore.frontiers import Candidates
from explore.graph import ExplorationGraph, build_graph
from explore.planner import plan
from explore.policies import DecisionState
from explore.robot import Measurements
from explore.seeds import TrialSeeds
from explore.virtual_map import build_virtual_map

#: Pose counts of the 100 m snapshots: the SLAM step at ~300 and ~2000 poses, the GCN's ~500-node
#: graph, and 1000 and 1500 for the ~5000-node batch (with 500 and 2000).
LONG_MARKS = (300, 500, 1000, 1500, 2000)
#: The 4000+ pose snapshot: issue 13's timing trial (100 m, random policy, trial 0), whose random
#: stream is the random policy's own (the seeded_random trajectory of long100 ends at 3974 poses).
RANDOM_MARK = 4500


@dataclass(frozen=True)
class Snapshot:
    """A frozen decision state (its own SLAM and simulator copies), its exploration graph, and the
    next step of the trajectory from there: the command and the measurements the true robot takes
    after it."""

    decision: DecisionState
    graph: ExplorationGraph
    next_command: np.ndarray
    next_measurements: Measurements

    @property
    def n_poses(self) -> int:
        return self.decision.slam.n_poses


def refresh(state: TrialState) -> None:
    """Marginals and virtual map of the current SLAM estimate, as ``TrialState.step`` leaves them."""
    state.marginals = state.slam.marginals()
    state.vmap = build_virtual_map(state.cfg, state.grid, state.slam.poses, state.marginals.pose_cov,
                                   state.slam.landmarks)


def snapshot(state: TrialState, cands: Candidates, next_command: np.ndarray) -> Snapshot:
    assert state.marginals is not None and state.vmap is not None
    slam = state.slam.copy()
    ds = DecisionState(state.cfg, state.grid, state.steps, slam, state.marginals, state.vmap, cands,
                       copy_simulator(state.sim))
    sim = copy_simulator(state.sim)
    sim.move(next_command)
    g = build_graph(state.cfg, state.grid, slam, state.marginals, state.vmap, cands)
    return Snapshot(ds, g, np.asarray(next_command, dtype=float), sim.sense())


def drive(state: TrialState, choose: Callable[[Candidates], int], marks: tuple[int, ...]) -> dict[int, Snapshot]:
    """Drive a trial by ``choose`` (candidates -> index) and return a snapshot at the first decision
    at or after each number of poses in ``marks``; driving stops at the last one."""
    out: dict[int, Snapshot] = {}
    todo = sorted(marks)
    while True:
        refresh(state)
        reason = state.done_reason()
        if reason is not None:
            raise AssertionError(f"trial ended ({reason}) at {state.slam.n_poses} poses before {todo}")
        cands = state.candidates()
        if len(cands) == 0:
            raise AssertionError(f"no frontier left at {state.slam.n_poses} poses before {todo}")
        commands = plan(state.cfg, state.slam.pose, cands.positions[choose(cands)])
        while todo and state.slam.n_poses >= todo[0]:
            out[todo.pop(0)] = snapshot(state, cands, commands[0])
        if not todo:
            return out
        for u in commands:  # TrialState.step without the per-step E-step and metrics
            state.sim.move(u)
            state.slam.step(u, state.sim.sense())
            state.distance += math.hypot(u[0], u[1])


def nearest(cands: Candidates) -> int:
    """Candidate 0 is the frontier nearest the robot."""
    return 0


def seeded_random(seed: int) -> Callable[[Candidates], int]:
    rng = np.random.default_rng(seed)
    return lambda cands: int(rng.integers(len(cands)))


def state40() -> Snapshot:
    """A 40 m decision state (paper profile, seeds (0, 40, 1)) after the initial scan and 30
    nearest-frontier decisions executed through ``TrialState.step`` itself: 106 poses, 6 mapped
    landmarks, 7 candidates (a 40 m trial has 4 in the median, so this is a busier decision)."""
    state, _, _ = start_trial(make_config("paper", 40), TrialSeeds(0, 40, 1))
    for _ in range(30):
        for u in plan(state.cfg, state.slam.pose, state.candidates().positions[0]):
            state.step(u, "policy", 0)
    assert state.done_reason() is None
    cands = state.candidates()
    assert len(cands) >= 5 and state.slam.n_landmarks >= 4, (len(cands), state.slam.n_landmarks)
    return snapshot(state, cands, plan(state.cfg, state.slam.pose, cands.positions[0])[0])


def long100() -> dict[int, Snapshot]:
    """A 100 m paper-profile trial (seeds (0, 100, 0)) driven by seeded random-frontier decisions
    (a 100 m nearest trial ends near 1100 poses) past 2000 poses, with a snapshot at the first
    decision after each of LONG_MARKS poses."""
    state, _, _ = start_trial(make_config("paper", 100), TrialSeeds(0, 100, 0))
    return drive(state, seeded_random(0), LONG_MARKS)


def policy_random(seeds: TrialSeeds) -> Callable[[Candidates], int]:
    """The random-frontier policy's choice (``RandomFrontier.decide``) from its own stream."""
    rng = seeds.policy_rng("random")
    return lambda cands: int(rng.integers(len(cands)))


def long100_random() -> Snapshot:
    """The 100 m random-policy trial 0 (paper profile, seeds (0, 100, 0), the policy's stream) at
    the first decision after RANDOM_MARK poses: about 21 s of CPU to build."""
    seeds = TrialSeeds(0, 100, 0)
    state, _, _ = start_trial(make_config("paper", 100), seeds)
    return drive(state, policy_random(seeds), (RANDOM_MARK,))[RANDOM_MARK]
