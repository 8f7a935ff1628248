"""A Gymnasium environment over one trial (docs/api.md "Train in Gymnasium"): one step is one decision.

``FrontiersEnv`` steps ``explore.episode.Episode``, the same object ``run_episode`` drives, so a step
costs what a decision costs in ``explore-bench run`` plus the observation (the graph the ``gnn``
policy reads). Importing this module registers it as ``explore_bench/Frontiers-v0`` (Gymnasium 1.x
has no entry-point plugins); ``gymnasium.make("explore.gym_env:explore_bench/Frontiers-v0", ...)``
imports it on the way.

* Action: the index of a frontier candidate, ``Discrete(1 + N)`` with N the world's landmark count
  (at most one candidate per mapped landmark plus the nearest); ``info["action_mask"]`` and
  ``action_masks()`` (sb3-contrib's MaskablePPO convention) say which indices exist. An index outside
  the mask is replaced by candidate 0, the nearest frontier, and ``info["action_valid"]`` is False.
* Observation: ``Dict(graph=Graph(nodes (n, 16), edges (2E, 6), edge_links (2E, 2)), context=Box(9))``,
  ``explore.gnn.graph_inputs`` of ``explore.graph.build_graph`` (raw, not standardised); the node
  order is landmarks, poses, then the K candidates in candidate order, so candidate k is node
  ``n - K + k``. The paper's five features: ``env.unwrapped.graph`` (an ``ExplorationGraph``).
* Seeds: ``reset(seed=S, options={"trial": k})`` is trial k of root seed S in the environment's
  ``domain`` ("train", the default, never shares a world with an evaluation; "eval" is the trial k
  that ``explore-bench run --seed S`` runs for every policy). ``reset()`` without a seed goes on
  with the next trial of the last root (0 at first).
* Episode end: ``terminated`` where the trial ends by ``explored`` or ``no_frontier``, ``truncated``
  at ``max_steps``; ``info["reason"]`` names it.
* The true simulator is never in the observation or info unless ``simulator=True``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from explore.config import Config, make_config, override
from explore.em import em_rewards, needs_simulator, utility
from explore.episode import Episode
from explore.gnn import FEATURE_NAMES, FEATURE_SET, N_CTX, N_EDGE, N_NODE, GraphInputs, graph_inputs
from explore.graph import ExplorationGraph, build_graph
from explore.planner import path_cost
from explore.policies import Decision, DecisionState
from explore.seeds import EVAL, TRAIN, TrialSeeds

ENV_ID = "explore_bench/Frontiers-v0"
DOMAINS = {"train": TRAIN, "eval": EVAL}
#: The smallest distance a decision's entropy reduction is divided by (metres): a decision whose
#: plan is all rotation still counts.
MIN_METRES = 0.1


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What one decision changed: U (sum of tr Sigma_v over the counted cells, m^2) and alpha before,
    U after, the path cost D of the executed commands, the binary map entropy (nats) and the
    explored fraction before and after, and the distance driven (m)."""

    u_before: float
    alpha_before: float
    u_after: float
    cost: float
    entropy_before: float
    entropy_after: float
    explored_before: float
    explored_after: float
    metres: float
    em_reward: float


def reward_utility(o: Outcome) -> float:
    """EM's objective on what happened: (U_before - U_after) - alpha_before * D."""
    return o.u_before - o.u_after - o.alpha_before * o.cost


def reward_entropy_per_m(o: Outcome) -> float:
    """Binary map entropy removed per metre driven: (H_before - H_after) / max(d, MIN_METRES)."""
    return (o.entropy_before - o.entropy_after) / max(o.metres, MIN_METRES)


def reward_explored(o: Outcome) -> float:
    """The explored fraction gained: explored_after - explored_before."""
    return o.explored_after - o.explored_before


def reward_em(o: Outcome) -> float:
    """EM's predicted reward r_a of the chosen candidate (its forward simulation, before acting)."""
    return o.em_reward


#: Rewards by name (docs/api.md has each formula).
REWARDS: dict[str, Callable[[Outcome], float]] = {
    "utility": reward_utility, "entropy_per_m": reward_entropy_per_m, "explored": reward_explored, "em": reward_em,
}


def env_config(profile: str = "paper", map_size: float = 40.0,
               config: Mapping[str, Mapping[str, Any]] | None = None) -> Config:
    """The trial's config: the profile at ``map_size`` metres, with ``config[section][field]`` over it
    (the keys of ``explore-bench run --set``; e.g. ``{"termination": {"max_steps": 60}}``)."""
    cfg = make_config(profile, float(map_size))
    return override(cfg, config) if config else cfg


class FrontiersEnv(gym.Env):
    """One trial of frontier exploration under SLAM uncertainty, one decision per step (module doc).

    ``profile`` "paper" or "lab"; ``map_size`` metres; ``reward`` a name of ``REWARDS``; ``config``
    overrides of the profile (``env_config``); ``domain`` "train" or "eval" (the seed tree);
    ``simulator`` opts in to the truth: ``info["true_pose"]`` (3,) and ``info["true_landmarks"]``
    (N, 2), and EM's oracle mode for ``reward="em"`` under a profile that uses it; ``features`` the
    gnn input set of the observation (``explore.gnn.FEATURE_NAMES``; default the current, scale-free
    ``FEATURE_SET``; a network trained on another set reads that one)."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, profile: str = "paper", map_size: float = 40.0, reward: str = "utility",
                 config: Mapping[str, Mapping[str, Any]] | None = None, domain: str = "train",
                 simulator: bool = False, features: str = FEATURE_SET) -> None:
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {', '.join(REWARDS)}, got {reward!r}")
        if domain not in DOMAINS:
            raise ValueError(f"domain must be one of {', '.join(DOMAINS)}, got {domain!r}")
        if features not in FEATURE_NAMES:
            raise ValueError(f"features must be one of {', '.join(FEATURE_NAMES)}, got {features!r}")
        self.features = features
        self.cfg = env_config(profile, map_size, config)
        if reward == "em" and needs_simulator(self.cfg) and not simulator:
            raise ValueError("reward 'em' under em.mode = oracle reads the true simulator: pass simulator=True, "
                             "or config={'em': {'mode': 'belief'}}")
        self.reward_name, self.reward_fn = reward, REWARDS[reward]
        self.domain, self.simulator = DOMAINS[domain], bool(simulator)
        self.n_actions = 1 + self.cfg.world.n_landmarks
        box = lambda n: spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)
        self.observation_space = spaces.Dict({"graph": spaces.Graph(node_space=box(N_NODE), edge_space=box(N_EDGE)),
                                              "context": box(N_CTX)})
        self.action_space = spaces.Discrete(self.n_actions)
        self.root, self.trial = 0, -1
        self.episode: Episode | None = None
        self.state: DecisionState | None = None
        self.graph: ExplorationGraph | None = None
        self.inputs: GraphInputs | None = None

    # -- gymnasium --------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Trial ``options["trial"]`` (default: the next one) of root ``seed`` (default: the last)."""
        super().reset(seed=seed)
        if seed is not None:
            self.root = int(seed)
        trial = (options or {}).get("trial")
        self.trial = int(trial) if trial is not None else (0 if seed is not None else self.trial + 1)
        self.seeds = TrialSeeds(self.root, self.cfg.world.map_size, self.trial, self.domain)
        self.episode = Episode(self.cfg, self.seeds, "gym", simulator=self.simulator)
        self.episode.start()
        self._observe()
        return self._obs(), self._info(None, 0)

    def step(self, action):
        ep = self.episode
        if ep is None:
            raise RuntimeError("step() before reset()")
        if ep.reason is not None:  # ended before the first decision (or stepped past the end)
            return self._obs(), 0.0, ep.reason != "max_steps", ep.reason == "max_steps", self._info(None, 0)
        ds = self.state
        assert ds is not None
        a = int(action)
        valid = 0 <= a < len(ds.candidates)
        choice = a if valid else 0
        t0 = time.perf_counter()
        em_reward = float(em_rewards(ds).raw[choice]) if self.reward_name == "em" else math.nan
        k = len(ds.candidates)
        scores = np.zeros(k)
        scores[choice] = 1.0
        decision = Decision(choice, scores, ds.candidates.positions[choice].copy())
        dt = time.perf_counter() - t0
        tr = ep.state
        u0, alpha0 = utility(self.cfg, ds.vmap)
        assert tr.last is not None
        before = tr.last.metrics
        steps0 = tr.steps
        reason = ep.apply(decision, dt)
        taken = tr.steps - steps0
        after = tr.last.metrics
        assert tr.vmap is not None
        u1, _ = utility(self.cfg, tr.vmap)
        outcome = Outcome(u0, alpha0, u1, path_cost(self.cfg, ep.commands[:taken]), before.map_entropy_true,
                          after.map_entropy_true, before.explored, after.explored,
                          after.distance - before.distance, em_reward)
        reward = float(self.reward_fn(outcome))
        self._observe()
        info = self._info(outcome, taken)
        info["action_valid"] = valid
        info["reward"] = reward
        return self._obs(), reward, reason in ("explored", "no_frontier"), reason == "max_steps", info

    def action_masks(self) -> np.ndarray:
        """(1 + N,) bool: which action indices are candidates now (MaskablePPO reads this)."""
        mask = np.zeros(self.n_actions, dtype=bool)
        if self.graph is not None:
            mask[:self.graph.frontier_nodes.size] = True
        return mask

    # -- internals ----------------------------------------------------------------------------------
    def _observe(self) -> None:
        """The decision state and its graph; at the end, the graph of the final belief (with the
        frontier candidates left, if any)."""
        ep = self.episode
        assert ep is not None
        self.state = ep.decision_state()
        tr = ep.state
        cands = self.state.candidates if self.state is not None else tr.candidates()
        assert tr.marginals is not None and tr.vmap is not None
        self.graph = build_graph(self.cfg, tr.grid, tr.slam, tr.marginals, tr.vmap, cands)
        self.inputs = graph_inputs(self.graph, self.features)

    def _obs(self) -> dict[str, Any]:
        gi = self.inputs
        assert gi is not None
        return {"graph": spaces.GraphInstance(gi.x, gi.e, np.stack([gi.src, gi.dst], 1)), "context": gi.ctx}

    def _info(self, outcome: Outcome | None, taken: int) -> dict[str, Any]:
        ep = self.episode
        assert ep is not None
        tr = ep.state
        assert tr.last is not None
        m = tr.last.metrics
        info: dict[str, Any] = {f.name: getattr(m, f.name) for f in dataclasses.fields(m)}
        info.update(action_mask=self.action_masks(), n_candidates=int(self.graph.frontier_nodes.size)
                    if self.graph is not None else 0, steps=tr.steps, decisions=ep.decisions,
                    steps_taken=taken, trial=self.trial, seed=self.root, world_attempt=ep.attempt)
        if ep.reason is not None:
            info["reason"] = ep.reason
        if outcome is not None:
            info.update({f"reward_{name}": float(fn(outcome)) for name, fn in REWARDS.items()
                         if name != "em" or self.reward_name == "em"})
        if self.simulator:
            info["true_pose"] = tr.sim.pose.copy()
            info["true_landmarks"] = tr.world.landmarks.copy()
        return info


def register() -> None:
    """Register ``ENV_ID`` with Gymnasium (done on import; harmless twice)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="explore.gym_env:FrontiersEnv")


register()
