"""``rl``: a frontier policy trained by masked policy gradient in explore-bench's Gymnasium environment.

The network scores each frontier candidate alone: an MLP over the candidate's node inputs (the
16 ``explore.gnn.NODE_FEATURES`` of its node in the exploration graph) and the graph's 9 context
features, standardised with statistics stored beside the weights, plus a learned weight on the
``is_nearest`` input (it starts at 1.5, so the untrained policy is close to nearest-frontier and
training explores around it); a softmax over the candidates is the policy it was trained as
(``train.py``). In a benchmark it takes the arg-max.

The same features in training and evaluation: the environment's observation is
``explore.gnn.graph_inputs`` of ``explore.graph.build_graph`` at the decision state, and ``decide``
builds exactly that from the ``DecisionState`` it is handed. It never reads the simulator.
``--policy-arg rl.weights=PATH`` runs other weights (a ``.npz`` written by ``train.py``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from explore.config import Config
from explore.gnn import LEGACY_FEATURE_SET, GraphInputs, graph_inputs
from explore.graph import build_graph
from explore.policies import Decision, DecisionState

__version__ = "0.1.0"
WEIGHTS = Path(__file__).with_name("policy.npz")
LAYERS = ("w1", "b1", "w2", "b2", "w3", "b3", "prior")
#: The gnn input set the shipped ``policy.npz`` was trained on (the environment's ``features=``): the
#: first, unbounded set; retraining on ``explore.gnn.FEATURE_SET`` (the scale-free one) means changing it
#: here and rerunning train.py.
FEATURES = LEGACY_FEATURE_SET

#: Column of the ``is_nearest`` node input in the candidate features (explore.gnn.NODE_FEATURES).
NEAREST = 14


def candidate_features(gi: GraphInputs) -> np.ndarray:
    """(K, 16 + 9) float32: each candidate's node inputs and the graph context."""
    f = gi.x[gi.frontier_nodes]
    return np.concatenate([f, np.broadcast_to(gi.ctx, (f.shape[0], gi.ctx.size))], 1).astype(np.float32)


def load(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        params = {k: z[k].astype(np.float32) for k in z.files}
    missing = [k for k in ("mean", "std", *LAYERS) if k not in params]
    if missing:
        raise ValueError(f"{path}: not rl policy weights (missing {', '.join(missing)})")
    return params


def logits(params: dict[str, np.ndarray], feats: np.ndarray) -> np.ndarray:
    """(K,) one logit per candidate (the numpy twin of train.Net.forward)."""
    h = (feats - params["mean"]) / params["std"]
    h = np.tanh(h @ params["w1"] + params["b1"])
    h = np.tanh(h @ params["w2"] + params["b2"])
    prior = float(params["prior"].reshape(-1)[0])
    return (h @ params["w3"] + params["b3"]).reshape(-1).astype(float) + prior * feats[:, NEAREST]


class RLPolicy:
    name = "rl"

    def __init__(self, cfg: Config, rng: np.random.Generator, weights: str | None = None) -> None:
        self.cfg, self.rng = cfg, rng  # deterministic at evaluation (arg-max)
        self.params = load(weights or WEIGHTS)

    def decide(self, state: DecisionState) -> Decision:
        g = build_graph(state.cfg, state.grid, state.slam, state.marginals, state.vmap, state.candidates)
        z = logits(self.params, candidate_features(graph_inputs(g, FEATURES)))
        p = np.exp(z - z.max())
        p /= p.sum()
        choice = int(np.argmax(z))
        return Decision(choice, z, state.candidates.positions[choice].copy(),
                        extras={"probability": p, "entropy": float(-(p * np.log(p + 1e-12)).sum())})


def make_policy(cfg: Config, rng: np.random.Generator, **args: object) -> RLPolicy:
    """The entry point's factory; takes ``weights`` (a path) only."""
    unknown = sorted(set(args) - {"weights"})
    if unknown:
        raise ValueError(f"rl takes weights, not {', '.join(unknown)}")
    w = args.get("weights")
    if w is not None and not isinstance(w, str):
        raise ValueError(f"rl.weights must be a path, got {w!r}")
    return RLPolicy(cfg, rng, w)
