"""The Policy protocol and the baseline policies (docs/algorithm.md §9, docs/policies.md).

A policy sees the belief (``DecisionState``: the SLAM estimate and its marginals, the virtual map,
the frontier candidates) and returns the chosen candidate and one score per candidate. It owns a
``numpy.random.Generator`` for any randomness of its own, given by its factory. The true simulator
is handed over only to a policy that says so (``uses_simulator = True``, see ``sees_simulator``);
the harness records that flag. EM and the learned policies fit the same protocol;
``explore.registry`` maps names to factories.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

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
    """What a policy may look at, all in the world frame of the map (metres, radians): ``cfg`` the
    trial's resolved config, ``grid`` the cells, ``step`` the steps so far, ``slam`` the estimate
    (``slam.pose`` the current pose, ``slam.poses``, ``slam.landmarks``), ``marginals`` its
    covariances, ``vmap`` the virtual map, ``candidates`` the frontier candidates (candidate 0 is the
    nearest). ``simulator`` is the ground truth and is None unless the policy opted in
    (``uses_simulator``): only the oracle EM (the lab code's forward simulation, quirk Q4) needs it.
    Treat every field as read-only."""

    cfg: Config
    grid: Grid
    step: int
    slam: Slam
    marginals: Marginals
    vmap: VirtualMap
    candidates: Candidates
    simulator: Simulator | None = None


@dataclass(frozen=True)
class Decision:
    """choice: index into the candidates; scores (K,) one per candidate (higher is better);
    goal (2,) where to go (the chosen candidate's cell centre unless the policy picked a frontier
    cell outside the reduced set); extras: small JSON-serialisable values for the record (per-candidate
    arrays, numbers, strings; at most 32 KiB as JSON), written to decisions.parquet's ``extras`` column
    and the recording's decision log; timings:
    named parts of the decision's wall time, seconds (e.g. the GCN's graph build and forward pass)."""

    choice: int
    scores: np.ndarray
    goal: np.ndarray
    extras: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


class Policy(Protocol):
    """``decide`` is called once per decision of one trial, in order; a policy may keep whatever
    it likes between the decisions of its trial (a new policy is built for every trial). Optional
    attribute ``uses_simulator = True``: the policy is handed the true simulator."""

    name: str

    def decide(self, state: DecisionState) -> Decision: ...


class InvalidDecision(ValueError):
    """A policy returned a Decision the episode cannot use (the trial fails, naming the policy)."""


def check_decision(decision: object, n_candidates: int, policy_name: str) -> None:
    """Refuse a ``Decision`` that cannot be used or stored, naming the policy (``InvalidDecision``):
    not a Decision; ``choice`` not an integer in [-1, K) (-1: a frontier cell outside the candidate
    set, whose goal is the ``goal``, as ``RandomFrontier`` with ``random_from_all_cells``);
    ``scores`` not K finite numbers; ``goal`` not two finite numbers. Called by the episode on every
    decision, before it is planned or recorded."""
    def refuse(what: str) -> InvalidDecision:
        return InvalidDecision(f"policy {policy_name!r} returned an invalid decision: {what}")

    if not isinstance(decision, Decision):
        raise refuse(f"{type(decision).__name__} instead of an explore.policies.Decision")
    choice = decision.choice
    if isinstance(choice, (bool, np.bool_)) or not isinstance(choice, (int, np.integer)):
        raise refuse(f"choice {choice!r} is not an integer")
    if not -1 <= int(choice) < n_candidates:
        raise refuse(f"choice {int(choice)} is not a candidate (0..{n_candidates - 1}, or -1 for a cell outside "
                     "the candidate set)")
    for what, value, shape in (("scores", decision.scores, (n_candidates,)), ("goal", decision.goal, (2,))):
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise refuse(f"{what} are not numbers") from None
        if arr.shape != shape:
            raise refuse(f"{what} have shape {arr.shape}, expected {shape} ({n_candidates} candidates)"
                         if what == "scores" else f"goal has shape {arr.shape}, expected (2,)")
        if not np.isfinite(arr).all():
            raise refuse(f"{what} hold {'NaN' if np.isnan(arr).any() else 'inf'}"
                         if what == "scores" else "goal is not finite")


def sees_simulator(policy: object) -> bool:
    """Whether the policy opted in to the true simulator (its ``uses_simulator`` attribute)."""
    return bool(getattr(policy, "uses_simulator", False))


def _no_arguments(name: str, args: dict[str, object]) -> None:
    if args:
        raise ValueError(f"policy {name} takes no arguments, got {', '.join(sorted(args))}")


class NearestFrontier:
    """Go to the frontier cell nearest the estimated robot position (candidate 0)."""

    name = "nearest"

    def __init__(self, cfg: Config, rng: np.random.Generator, **args: object) -> None:
        _no_arguments(self.name, args)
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

    def __init__(self, cfg: Config, rng: np.random.Generator, **args: object) -> None:
        _no_arguments(self.name, args)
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
