"""One trial: initial scan, then decide -> plan -> step until termination (docs/algorithm.md §1.3-1.7).

The loop is ``Episode`` (start, decision_state, apply, finish); ``run_episode`` drives it with a
policy, ``explore.gym_env`` steps it one decision at a time for a learning agent.

The episode does no I/O: it hands per-step and per-decision records to an observer. Records hold
arrays owned by the episode that may be replaced but are never mutated after the record is made;
an observer that keeps them past the call should still copy what it keeps.

Seeds (docs/design.md "Determinism and pairing"): one root seed; ``TrialSeeds`` derives, per map size,
trial index and world attempt, independent streams for world, start, motion noise and sensor noise
that do not depend on the policy, and a separate stream per policy name. The motion and sensor
streams consume a fixed number of draws per step, so two policies on one trial see the same noise
at the same step (common random numbers). A world whose initial scan maps nothing is redrawn with
the next attempt index; the attempt is in the summary, and it is the same for every policy.
"""

from __future__ import annotations

import math
import time

import numpy as np

from explore.config import Config
from explore.frontiers import Candidates, candidates
from explore.geometry import Grid
from explore.metrics import (
    StepMetrics,
    landmark_error,
    landmark_uncertainty,
    map_entropy_binary,
    map_entropy_lab,
    max_pose_uncertainty,
)
from explore.planner import plan
from explore.policies import Decision, DecisionState, Policy, check_decision, sees_simulator
from explore.records import (
    DecisionRecord,
    EpisodeStart,
    EpisodeSummary,
    NullObserver,
    Observer,
    Phase,
    Reason,
    StepRecord,
    StepTiming,
)
from explore.registry import make_policy
from explore.robot import Simulator
from explore.seeds import TrialSeeds
from explore.slam import Marginals, Slam
from explore.virtual_map import VirtualMap, build_virtual_map
from explore.world import World, make_world


class DegenerateWorld(RuntimeError):
    """Every world attempt mapped nothing in its initial scan."""


class TrialState:
    """The live state of one trial: the true simulator, SLAM, the virtual map after the last step."""

    def __init__(self, cfg: Config, grid: Grid, world: World, sim: Simulator) -> None:
        self.cfg, self.grid, self.world, self.sim = cfg, grid, world, sim
        self.slam = Slam(cfg, world.start, sim.sense())
        self.distance = 0.0
        self._sq_error, self._n_error = 0.0, 0  # running sums of the trajectory error (ATE)
        self.marginals: Marginals | None = None
        self.vmap: VirtualMap | None = None
        self.last: StepRecord | None = None

    @property
    def steps(self) -> int:
        return self.slam.n_poses - 1

    def step(self, u: np.ndarray, phase: Phase, decision: int) -> StepRecord:
        u = np.asarray(u, dtype=float)
        t0 = time.perf_counter()
        self.sim.move(u)
        self.slam.step(u, self.sim.sense())
        self.distance += math.hypot(u[0], u[1])
        slam, cfg, grid = self.slam, self.cfg, self.grid
        t1 = time.perf_counter()
        marg = slam.marginals()
        t2 = time.perf_counter()
        # the E-step waits until something reads it (a decision, a recording): docs/performance.md
        vmap = build_virtual_map(cfg, grid, slam.poses, marg.pose_cov, slam.landmarks, previous=self.vmap, lazy=True)
        t3 = time.perf_counter()
        self.marginals, self.vmap = marg, vmap
        est, true = slam.pose, self.sim.pose
        self._sq_error += (est[0] - true[0]) ** 2 + (est[1] - true[1]) ** 2
        self._n_error += 1
        metrics = StepMetrics(
            distance=self.distance,
            explored=vmap.explored,
            map_entropy=map_entropy_lab(grid, vmap.prob),
            map_entropy_true=map_entropy_binary(grid, vmap.prob),
            landmark_error=landmark_error(cfg, self.world.landmarks, slam.landmark_ids, slam.landmarks),
            landmark_uncertainty=landmark_uncertainty(cfg, self.world.n_landmarks, marg.landmark_cov),
            max_pose_uncertainty=max_pose_uncertainty(marg.pose_cov),
            n_landmarks_mapped=slam.n_landmarks,
            trajectory_error=math.sqrt(self._sq_error / self._n_error),
        )
        timing = StepTiming(t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t3)
        self.last = StepRecord(self.steps, phase, decision, u, self.sim.pose.copy(), slam.poses, marg.pose_cov,
                               slam.landmark_ids, slam.landmarks, marg.landmark_cov, vmap, metrics, timing)
        return self.last

    def done_reason(self) -> Reason | None:
        t = self.cfg.termination
        if self.vmap is not None and self.vmap.explored > t.explored_target:
            return "explored"
        if self.steps >= t.max_steps:
            return "max_steps"
        return None

    def candidates(self) -> Candidates:
        assert self.vmap is not None
        return candidates(self.cfg, self.grid, self.vmap.prob, self.slam.pose[:2], self.slam.landmarks)


def start_trial(cfg: Config, seeds: TrialSeeds) -> tuple[TrialState, int, list[StepRecord]]:
    """Build the world and run the initial scan, redrawing degenerate worlds. Returns the state, the
    world attempt used and the scan's step records. Independent of the policy."""
    grid = Grid.from_config(cfg)
    for attempt in range(cfg.termination.max_world_attempts):
        world_rng, start_rng, motion_rng, sensor_rng = seeds.streams(attempt)
        world = make_world(cfg, world_rng, start_rng)
        state = TrialState(cfg, grid, world, Simulator(cfg, world, motion_rng, sensor_rng))
        records = [state.step(np.asarray(u, dtype=float), "scan", -1) for u in cfg.motion.initial_scan]
        if state.slam.n_landmarks > 0:
            return state, attempt, records
    raise DegenerateWorld(
        f"trial {seeds.trial} (map {seeds.map_size} m, seed {seeds.root}): no landmark mapped in the initial "
        f"scan of {cfg.termination.max_world_attempts} world attempts"
    )


class Episode:
    """One trial stepped one decision at a time: the single implementation of the loop that
    ``run_episode`` drives and the Gymnasium environment (``explore.gym_env``) steps.

    ``start()`` builds the world and runs the initial scan; then, while ``decision_state()`` returns a
    state (None once the trial has ended: ``reason`` says why), the caller decides and hands the
    decision to ``apply(decision, time_s)``, which plans, reports the decision and executes the steps;
    ``finish()`` reports and returns the summary. ``simulator``: whether the decision state carries
    the true simulator (``explore.policies.sees_simulator`` of the policy)."""

    def __init__(self, cfg: Config, seeds: TrialSeeds, name: str, observer: Observer | None = None,
                 simulator: bool = False) -> None:
        self.cfg, self.seeds, self.name, self.simulator = cfg, seeds, name, simulator
        self.obs = observer if observer is not None else NullObserver()
        self.reason: Reason | None = None
        self.decisions = 0
        self._cands: Candidates | None = None
        self.commands = np.empty((0, 3))  # the plan of the last decision (T, 3)

    def start(self) -> None:
        self._t_start = time.perf_counter()
        self.state, self.attempt, scan = start_trial(self.cfg, self.seeds)
        self.obs.on_start(EpisodeStart(self.cfg, self.state.grid, self.state.world, self.seeds, self.name,
                                       self.attempt))
        for rec in scan:
            self.obs.on_step(rec)
        self.reason = self.state.done_reason()

    def decision_state(self) -> DecisionState | None:
        """The belief at the next decision (candidate 0 the nearest), or None when the trial has ended
        (``reason``: explored, max_steps or no_frontier). Computed once per decision."""
        if self.reason is not None:
            return None
        state = self.state
        if self._cands is None:
            self._cands = state.candidates()
        cands = self._cands
        if len(cands) == 0:
            self.reason = "no_frontier"
            return None
        assert state.marginals is not None and state.vmap is not None
        state.vmap.complete()  # the map's E-step, before (and so outside) the policy's decision time
        return DecisionState(self.cfg, state.grid, state.steps, state.slam, state.marginals, state.vmap, cands,
                             state.sim if self.simulator else None)

    def apply(self, decision: Decision, time_s: float) -> str | None:
        """Plan to ``decision.goal``, report the decision (``time_s``: its wall time) and execute the
        plan until it ends or the trial does; returns the reason the trial ended, or None."""
        state, cands = self.state, self._cands
        assert self.reason is None and cands is not None, "apply() needs a decision_state() first"
        check_decision(decision, len(cands), self.name)  # a policy's answer is checked before it acts
        self.commands = commands = plan(self.cfg, state.slam.pose, decision.goal)
        self.obs.on_decision(DecisionRecord(self.decisions, state.steps, cands.positions, cands.cells,
                                            np.asarray(decision.scores, dtype=float), decision.choice,
                                            np.asarray(decision.goal, dtype=float), time_s, commands,
                                            decision.extras, decision.timings))
        for u in commands:
            self.obs.on_step(state.step(u, "policy", self.decisions))
            self.reason = state.done_reason()
            if self.reason is not None:
                break
        self.decisions += 1
        self._cands = None
        return self.reason

    def finish(self) -> EpisodeSummary:
        state = self.state
        assert state.last is not None and self.reason is not None
        summary = EpisodeSummary(self.name, self.reason, state.steps, self.decisions, state.distance,
                                 time.perf_counter() - self._t_start, self.attempt, state.last.metrics,
                                 state.slam.qr_fallback_step)
        self.obs.on_end(summary)
        return summary


def run_episode(cfg: Config, seeds: TrialSeeds, policy: Policy, observer: Observer | None = None,
                name: str | None = None) -> EpisodeSummary:
    """Run one trial of ``policy`` to termination, reporting to ``observer``. ``name``: the policy's
    name in the records (default ``policy.name``; a run names an alias, e.g. "em-a3"). The policy
    gets the true simulator only if it opted in (``explore.policies.sees_simulator``)."""
    name = policy.name if name is None else name
    episode = Episode(cfg, seeds, name, observer, sees_simulator(policy))
    episode.start()
    while (ds := episode.decision_state()) is not None:
        t0 = time.perf_counter()
        decision: Decision = policy.decide(ds)
        dt = time.perf_counter() - t0
        episode.apply(decision, dt)
    return episode.finish()


def run_trial(cfg: Config, root_seed: int, trial: int, policy_name: str,
              observer: Observer | None = None, *, factory: str | None = None, **policy_kwargs) -> EpisodeSummary:
    """Convenience: the seeds of (root_seed, map size, trial) and the named policy, built by the
    registered ``factory`` (default: the factory of that name; a run's alias names another) with
    ``policy_kwargs``. The policy's random stream follows ``policy_name``."""
    seeds = TrialSeeds(root_seed, cfg.world.map_size, trial)
    policy = make_policy(factory or policy_name, cfg, seeds.policy_rng(policy_name), **policy_kwargs)
    return run_episode(cfg, seeds, policy, observer, name=policy_name)


def warmup() -> None:
    """Load (or compile, the first time on a machine) the numba kernels on a tiny problem, so that
    the first trial of a process does not carry that cost in its wall time. Pure: no state kept."""
    from explore.config import make_config
    from explore.robot import Measurements

    cfg = make_config("paper", 20)
    grid = Grid.from_config(cfg)
    slam = Slam(cfg, np.zeros(3), Measurements(np.array([0]), np.array([0.5]), np.array([2.0])))
    slam.step(np.array([1.0, 0.0, 0.1]), Measurements(np.array([0]), np.array([0.6]), np.array([1.5])))
    marg = slam.marginals()
    build_virtual_map(cfg, grid, slam.poses, marg.pose_cov, slam.landmarks)

