"""The learned-policy kit (issue 23): what every policy that scores the exploration graph with trained
weights shares, so that a model's own module holds only its network, its weight format and its
scorer.

* ``LearnedModel``: how a model's weights become a policy: ``load`` (weight file -> model and
  metadata, ``explore.weights.WeightsError`` when it does not fit the config), ``scorer`` (model ->
  a fast callable graph -> one score per frontier candidate), the name of those scores in the
  decision's extras (``output``), and optionally ``reference``, the slow exact computation the
  scorer is checked and timed against;
* ``GraphPolicy``: build the graph, score it, take the arg-max (the first on a tie); weights from the
  ``weights`` argument, else ``cfg.graph.weights`` (``run --weights``), else ``shipped_weights``;
* ``EMTeacher``: the EM teacher of §8.2, which labels every candidate (Eq. 7) and keeps the sample,
  acting itself (a uniformly random label-1 frontier) or, with a learner and probability
  ``1 - beta``, leaving the choice to the learner (DAgger);
* ``shipped_weights(model, profile)``: the weights that ship inside the package.

A model is registered with ``explore.registry.register_learned`` (the registry then says it takes
weights, how to load them and which trainer makes them). Pure: no global random state; torch only in
the models' own modules.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from explore.config import Config
from explore.em import em_rewards, labels, needs_simulator
from explore.graph import ExplorationGraph, build_graph
from explore.policies import Decision, DecisionState

#: Where the shipped weights live: ``<model>_<profile>.pt``.
MODELS_DIR = Path(__file__).parent / "models"
DETOUR_UNIT = 10.0
"""Metres: ``GraphPolicy``'s ``detour`` charges its scores per this many metres of straight-line
distance beyond the nearest frontier's (the gnn's distance unit, two sensor ranges of the paper)."""


class Scorer(Protocol):
    def __call__(self, g: ExplorationGraph) -> np.ndarray: ...


@dataclass(frozen=True)
class LearnedModel:
    """How the weights of learned model ``name`` become a policy (see the module's docstring)."""

    name: str
    label: str
    """The model in messages, e.g. "GCN"."""
    load: Callable[[Path, Config | None], tuple[Any, dict]]
    scorer: Callable[[Any, Config], Scorer]
    output: str = "score"
    """The key of the scores in ``Decision.extras`` (the GCN's "probability", the gnn's "logit")."""
    reference: Callable[[Any, Config, ExplorationGraph], np.ndarray] | None = None
    """The exact computation on the whole graph (or its torch forward) that ``scorer`` shortcuts:
    what tests compare it with and ``explore-bench timing`` times beside it."""
    reference_label: str = "reference forward"
    models_dir: Path = MODELS_DIR
    """The folder of the shipped weights."""


@dataclass(frozen=True)
class Sample:
    """One teacher decision: the graph, the raw EM reward per candidate and the Eq. (7) labels."""

    graph: ExplorationGraph
    rewards: np.ndarray
    labels: np.ndarray

    def node_labels(self) -> np.ndarray:
        y = np.zeros(self.graph.n_nodes, dtype=np.float32)
        y[self.graph.frontier_nodes] = self.labels
        return y


def shipped_weights(model: str | LearnedModel, profile: str) -> Path:
    """The weights of ``model`` (a registered learned policy or its kit) shipped for ``profile``."""
    if isinstance(model, str):
        from explore.registry import learned_model

        model = learned_model(model)
    return model.models_dir / f"{model.name}_{profile}.pt"


class GraphPolicy:
    """Arg-max of a learned model's score over the frontier candidates (``kit``: the model)."""

    kit: ClassVar[LearnedModel]
    name = "graph"

    def __init__(self, cfg: Config, rng: np.random.Generator, weights: str | Path | None = None,
                 margin: float = 0.0, detour: float = 0.0) -> None:
        for key, v in (("margin", margin), ("detour", detour)):
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{key} must be a finite number >= 0, got {v!r}")
        self.cfg, self.margin, self.detour = cfg, float(margin), float(detour)
        path = weights or cfg.graph.weights
        self.model, self.meta = self.kit.load(Path(path) if path else shipped_weights(self.kit, cfg.profile), cfg)
        self.scorer = self.kit.scorer(self.model, cfg)

    @classmethod
    def of(cls, kit: LearnedModel) -> type[GraphPolicy]:
        """The policy class of ``kit`` (named after it)."""
        return type(f"{kit.label}Policy", (cls,), {"kit": kit, "name": kit.name, "__module__": cls.__module__})

    def score_graph(self, g: ExplorationGraph) -> np.ndarray:
        return self.scorer(g)

    def adjusted(self, s: np.ndarray, distances: np.ndarray) -> np.ndarray:
        """The scores the choice is taken on: with ``detour`` > 0, each candidate's score less
        ``detour`` per ``DETOUR_UNIT`` of its straight-line distance beyond the nearest frontier's
        (candidate 0; ``distances`` (K,) in metres from the robot); with ``detour`` 0, ``s`` itself.
        A run sets it with ``--policy-arg gnn.detour=W`` (docs/gcn.md, "Detour charge")."""
        if self.detour == 0.0:
            return s
        d = np.asarray(distances, dtype=float)
        return np.asarray(s, dtype=float) - self.detour * (d - d[0]) / DETOUR_UNIT

    def choose(self, s: np.ndarray) -> int:
        """The arg-max of the scores (the first on a tie), except that with ``margin`` > 0 the nearest
        frontier (candidate 0) is kept unless the best scores more than ``margin`` above it (in the
        scores' own units: the gnn's logits, the GCN's probabilities). ``margin`` 0 is the plain
        arg-max. A run sets it with ``--policy-arg gnn.margin=M`` (docs/gcn.md, "Deviation margin")."""
        choice = int(np.argmax(s))
        if self.margin > 0 and s[choice] - s[0] <= self.margin:
            return 0
        return choice

    def decide(self, state: DecisionState) -> Decision:
        """The decision time splits into the graph build and the forward pass (frontier outputs)."""
        t0 = time.perf_counter()
        g = build_graph(state.cfg, state.grid, state.slam, state.marginals, state.vmap, state.candidates)
        t1 = time.perf_counter()
        s = self.score_graph(g)
        t2 = time.perf_counter()
        pos = state.candidates.positions
        a = s if self.detour == 0.0 else self.adjusted(s, np.hypot(*(pos - state.slam.pose[:2]).T))
        choice = self.choose(a)
        return Decision(choice, a, pos[choice].copy(), {self.kit.output: s},
                        timings={"graph_s": t1 - t0, "forward_s": t2 - t1})


class Learner(Protocol):
    def score_graph(self, g: ExplorationGraph) -> np.ndarray: ...


class EMTeacher:
    """The EM teacher: at every decision it labels every candidate (the sample is kept); with
    probability ``beta`` the teacher acts (a uniformly random label-1 frontier, §8.2), otherwise the
    learner (any object with ``score_graph``, e.g. a ``GraphPolicy``). ``learner=None`` is the pure
    teacher, which draws nothing for the mixing. Randomness from the policy's own Generator."""

    name = "dagger"

    def __init__(self, cfg: Config, rng: np.random.Generator, learner: Learner | None = None,
                 beta: float = 0.0) -> None:
        self.cfg, self.rng, self.learner, self.beta = cfg, rng, learner, float(beta)
        self.uses_simulator = needs_simulator(cfg)  # the oracle teacher reads the true simulator
        self.samples: list[Sample] = []
        self.learner_acted: list[bool] = []

    def decide(self, state: DecisionState) -> Decision:
        g = build_graph(state.cfg, state.grid, state.slam, state.marginals, state.vmap, state.candidates)
        rw = em_rewards(state)
        lab = labels(state.cfg, rw.raw)
        self.samples.append(Sample(g, rw.raw, lab))
        teacher = self.learner is None or self.rng.random() < self.beta
        teacher_choice = int(self.rng.choice(np.flatnonzero(lab)))
        if teacher:
            choice, s = teacher_choice, rw.normalised
        else:
            assert self.learner is not None
            s = np.asarray(self.learner.score_graph(g), dtype=float)
            choice = int(np.argmax(s))
        self.learner_acted.append(not teacher)
        return Decision(choice, s, state.candidates.positions[choice].copy(),
                        {"reward": rw.raw, "label": lab.astype(float)})


class TeacherPolicy(EMTeacher):
    """The pure EM teacher of dataset generation (``em_teacher``; never registered to run)."""

    name = "em_teacher"

    def __init__(self, cfg: Config, rng: np.random.Generator) -> None:
        super().__init__(cfg, rng)
