"""What one trial hands its observer: the records of its start, steps, decisions and end, and the
observer protocol (docs/design.md "Data flow", step 5).

Light on purpose: this module imports numpy and the light science modules only (no gtsam, numba or
torch), so the tables, the report and the viewer can name the records without the SLAM stack.
Records hold arrays owned by the episode that may be replaced but are never mutated after the record
is made; an observer that keeps them past the call should still copy what it keeps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol, TypeAlias

import numpy as np

from explore.config import Config
from explore.geometry import Grid
from explore.metrics import StepMetrics
from explore.seeds import TrialSeeds
from explore.world import World

#: What a step belongs to: the initial scan or the execution of a decision.
Phase: TypeAlias = Literal["scan", "policy"]
#: Why a trial ended (docs/algorithm.md §1.7): the explored target, the step cap, no frontier left.
Reason: TypeAlias = Literal["explored", "max_steps", "no_frontier"]

if TYPE_CHECKING:
    from explore.virtual_map import VirtualMap  # numba: the records only name its type


@dataclass(frozen=True)
class EpisodeStart:
    cfg: Config
    grid: Grid
    world: World
    seeds: TrialSeeds
    policy: str
    world_attempt: int


@dataclass(frozen=True)
class StepTiming:
    """Wall time of the parts of one step, seconds: SLAM update (motion, sensing, iSAM2 update and
    estimate), marginal recovery, virtual-map rebuild (occupancy + E-step), metrics."""

    slam_s: float
    marginals_s: float
    vmap_s: float
    metrics_s: float

    @property
    def total_s(self) -> float:
        return self.slam_s + self.marginals_s + self.vmap_s + self.metrics_s


@dataclass(frozen=True)
class StepRecord:
    """After one executed step. step: pose index (1.. ; the initial scan is steps 1-4);
    phase: "scan" or "policy"; decision: index of the decision being executed (-1 in the scan).
    poses (P, 3) estimated trajectory; true_pose (3,); landmark_ids (M,), landmarks (M, 2),
    landmark_cov (M, 2, 2); pose_cov (P, 3, 3)."""

    step: int
    phase: Phase
    decision: int
    command: np.ndarray
    true_pose: np.ndarray
    poses: np.ndarray
    pose_cov: np.ndarray
    landmark_ids: np.ndarray
    landmarks: np.ndarray
    landmark_cov: np.ndarray
    vmap: VirtualMap
    metrics: StepMetrics
    timing: StepTiming

    @property
    def pose(self) -> np.ndarray:
        return self.poses[-1]


@dataclass(frozen=True)
class DecisionRecord:
    """One decision: candidates (K, 2) and cells (K,), one score each, the choice, the goal, the
    wall time of ``policy.decide`` alone, the planned commands (T, 3), the policy's extras (small
    JSON-serialisable values, e.g. per-candidate arrays) and any named parts of the decision time."""

    decision: int
    step: int
    candidates: np.ndarray
    candidate_cells: np.ndarray
    scores: np.ndarray
    choice: int
    goal: np.ndarray
    time_s: float
    commands: np.ndarray
    extras: dict[str, Any] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class EpisodeSummary:
    policy: str
    reason: Reason
    steps: int
    decisions: int
    distance: float
    wall_time_s: float
    world_attempt: int
    final: StepMetrics
    qr_fallback_step: int = -1
    """The step at which iSAM2's Cholesky found the system indeterminate and the trial went on with
    QR (``explore.slam.Slam._rebuild_with_qr``); -1: it never did."""


class Observer(Protocol):
    def on_start(self, start: EpisodeStart) -> None: ...

    def on_step(self, record: StepRecord) -> None: ...

    def on_decision(self, record: DecisionRecord) -> None: ...

    def on_end(self, summary: EpisodeSummary) -> None: ...


class NullObserver:
    def on_start(self, start: EpisodeStart) -> None:
        pass

    def on_step(self, record: StepRecord) -> None:
        pass

    def on_decision(self, record: DecisionRecord) -> None:
        pass

    def on_end(self, summary: EpisodeSummary) -> None:
        pass
