"""The paper's GCN (docs/algorithm.md §8): model, batching, training loop, weight files, the policy.

H1 = ReLU(Â S W1 + b1), H2 = Dropout_0.5(H1), y = sigmoid(Â H2 W3 + b3), Â = D^-1/2 (A + s I) D^-1/2
with A the distance-weighted adjacency and s the self-loop weight (1 paper, 2 code). Pure torch,
sparse adjacency; graphs of different sizes are batched as a disjoint union. Loss: weighted binary
cross-entropy, w1 = 21, w0 = 1 (``BCEWithLogits`` with pos_weight). Weight files are plain
``torch.save`` dictionaries with a format tag and the metadata needed to check they fit.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from explore.config import Config
from explore.graph import ExplorationGraph
from explore.learned import GraphPolicy, LearnedModel
from explore.learned import Sample as Sample  # re-exported: where it lived before
from explore.learned import TeacherPolicy as TeacherPolicy  # re-exported: the EM teacher of dataset generation
from explore.learned import shipped_weights as shipped
from explore.training_config import TrainConfig as TrainConfig  # re-exported: its light home
from explore.weights import WeightsError as WeightsError  # re-exported: where it lived before
from explore.weights import check_meta, load_state, pack, unpack

FORMAT = "explore-bench-gcn/1"
N_FEATURES = 5


def normalised_adjacency(edges: np.ndarray, weights: np.ndarray, n: int, self_loop: float) -> torch.Tensor:
    """Â as a sparse (n, n) COO tensor from undirected pairs (E, 2) with weights (E,)."""
    e = torch.as_tensor(np.asarray(edges, dtype=np.int64)).reshape(-1, 2)
    w = torch.as_tensor(np.asarray(weights, dtype=np.float32)).reshape(-1)
    loops = torch.arange(n)
    rows = torch.cat([e[:, 0], e[:, 1], loops])
    cols = torch.cat([e[:, 1], e[:, 0], loops])
    vals = torch.cat([w, w, torch.full((n,), float(self_loop))])
    deg = torch.zeros(n).index_add_(0, rows, vals)
    dinv = deg.clamp_min(1e-12).rsqrt()
    vals = dinv[rows] * vals * dinv[cols]
    return torch.sparse_coo_tensor(torch.stack([rows, cols]), vals, (n, n), check_invariants=False).coalesce()


@dataclass(frozen=True)
class Batch:
    """A disjoint union of graphs. x (N, 5); adj sparse (N, N); y (N,) labels (zeros when unknown);
    frontier (N,) bool; graph (N,) graph index of each node; offsets (G + 1,)."""

    x: torch.Tensor
    adj: torch.Tensor
    y: torch.Tensor
    frontier: torch.Tensor
    graph: torch.Tensor
    offsets: np.ndarray


def make_batch(graphs: Sequence[ExplorationGraph], self_loop: float,
               node_labels: Sequence[np.ndarray] | None = None) -> Batch:
    sizes = np.array([g.n_nodes for g in graphs])
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    n = int(offsets[-1])
    x = torch.as_tensor(np.concatenate([g.features for g in graphs]), dtype=torch.float32)
    edges = np.concatenate([g.edges + o for g, o in zip(graphs, offsets[:-1])])
    weights = np.concatenate([g.weights for g in graphs])
    frontier = torch.zeros(n, dtype=torch.bool)
    for g, o in zip(graphs, offsets[:-1]):
        frontier[torch.as_tensor(g.frontier_nodes + o)] = True
    y = torch.zeros(n)
    if node_labels is not None:
        y = torch.as_tensor(np.concatenate(node_labels), dtype=torch.float32)
    graph = torch.as_tensor(np.repeat(np.arange(len(graphs)), sizes))
    return Batch(x, normalised_adjacency(edges, weights, n, self_loop), y, frontier, graph, offsets)


class Dropout(nn.Module):
    """Inverted dropout drawing from its own ``torch.Generator`` (never the global one); off in eval."""

    def __init__(self, p: float, generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.p = p
        self.generator = generator

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0:
            return x
        keep = torch.rand(x.shape, generator=self.generator) >= self.p
        return x * keep / (1.0 - self.p)


class GCN(nn.Module):
    """Two graph convolutions 5 -> hidden -> 1 with ReLU, dropout and a sigmoid (on ``predict``).
    Parameters are initialised like ``nn.Linear`` but from the given generator."""

    def __init__(self, hidden: int = 1000, dropout: float = 0.5, generator: torch.Generator | None = None) -> None:
        super().__init__()
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        self.lin1 = nn.Linear(N_FEATURES, hidden)
        self.drop = Dropout(dropout, gen)
        self.lin2 = nn.Linear(hidden, 1)
        with torch.no_grad():
            for lin in (self.lin1, self.lin2):
                bound = 1.0 / lin.in_features ** 0.5
                lin.weight.uniform_(-bound, bound, generator=gen)
                lin.bias.uniform_(-bound, bound, generator=gen)

    def forward(self, x: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        """Logits (N,)."""
        h = torch.relu(self.lin1(adj @ x))  # (Â S) W1 = Â (S W1): the cheaper order
        h = self.drop(h)
        return (adj @ (h @ self.lin2.weight.T)).squeeze(-1) + self.lin2.bias

    def predict(self, x: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.forward(x, adj))


class FrontierScorer:
    """Exact inference of a trained GCN for the frontier nodes only.

    The output of node f depends on H at f's neighbours, and H at a node on S at its neighbours, so
    only the 2-hop neighbourhood of the frontiers is touched (the current pose and the landmarks
    attached to frontiers, and their neighbours). Same numbers as ``GCN.predict`` on the whole graph
    (checked in a test), at a fraction of the cost on long trajectories."""

    def __init__(self, model: GCN, self_loop: float) -> None:
        self.w1 = model.lin1.weight.detach().numpy().T.astype(np.float32)  # (5, hidden)
        self.b1 = model.lin1.bias.detach().numpy().astype(np.float32)
        self.w2 = model.lin2.weight.detach().numpy().reshape(-1).astype(np.float32)
        self.b2 = float(model.lin2.bias.detach().numpy()[0])
        self.self_loop = float(self_loop)

    def __call__(self, g: ExplorationGraph) -> np.ndarray:
        n = g.n_nodes
        src = np.concatenate([g.edges[:, 0], g.edges[:, 1]])
        dst = np.concatenate([g.edges[:, 1], g.edges[:, 0]])
        w = np.concatenate([g.weights, g.weights]).astype(np.float64)
        deg = np.bincount(src, weights=w, minlength=n) + self.self_loop
        dinv = 1.0 / np.sqrt(np.maximum(deg, 1e-12))
        f = g.frontier_nodes
        hop1 = np.zeros(n, dtype=bool)
        hop1[f] = True
        hop1[dst[hop1[src]]] = True
        nodes1 = np.flatnonzero(hop1)
        # (Â S) at the 1-hop nodes
        pos = np.full(n, -1, dtype=np.int64)
        pos[nodes1] = np.arange(nodes1.size)
        sel = hop1[src]
        x = g.features.astype(np.float64)
        ax = np.zeros((nodes1.size, x.shape[1]))
        np.add.at(ax, pos[src[sel]], (dinv[src[sel]] * w[sel] * dinv[dst[sel]])[:, None] * x[dst[sel]])
        ax += (self.self_loop * dinv[nodes1] ** 2)[:, None] * x[nodes1]
        h = np.maximum(ax.astype(np.float32) @ self.w1 + self.b1, 0.0) @ self.w2  # (|hop1|,)
        # Â (H w2) at the frontier nodes
        hw = np.zeros(n)
        hw[nodes1] = h
        fpos = np.full(n, -1, dtype=np.int64)
        fpos[f] = np.arange(f.size)
        selb = fpos[src] >= 0
        out = np.zeros(f.size)
        np.add.at(out, fpos[src[selb]], dinv[src[selb]] * w[selb] * dinv[dst[selb]] * hw[dst[selb]])
        out += self.self_loop * dinv[f] ** 2 * hw[f] + self.b2
        return 1.0 / (1.0 + np.exp(-out))


def train(samples: Sequence[Sample], tc: TrainConfig, self_loop: float,
          progress: Callable[[int, int, float], None] | None = None) -> tuple[GCN, list[float]]:
    """Train on the samples with the round schedule; returns the model (in eval mode) and the loss
    after every optimisation step. Deterministic for a given seed (torch Generator, CPU)."""
    gen = torch.Generator().manual_seed(tc.seed)
    model = GCN(tc.hidden, tc.dropout, gen)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr)
    lossf = nn.BCEWithLogitsLoss(pos_weight=torch.tensor(tc.positive_weight), reduction="mean")
    rng = np.random.default_rng(tc.seed)
    losses: list[float] = []
    model.train()
    total = tc.rounds * tc.epochs_per_round
    for r in range(tc.rounds):
        pick = rng.choice(len(samples), size=min(tc.batch_graphs, len(samples)), replace=False)
        b = make_batch([samples[i].graph for i in pick], self_loop, [samples[i].node_labels() for i in pick])
        mask = b.frontier if tc.loss_nodes == "frontiers" else torch.ones_like(b.frontier)
        for e in range(tc.epochs_per_round):
            opt.zero_grad()
            logits = model(b.x, b.adj)
            loss = lossf(logits[mask], b.y[mask])
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if progress is not None:
                progress(r * tc.epochs_per_round + e + 1, total, losses[-1])
    model.eval()
    return model, losses


@dataclass(frozen=True)
class HeldOut:
    """How often the top-ranked frontier has label 1, over held-out decisions."""

    decisions: int
    gcn: float
    random: float
    nearest: float


def evaluate(model: GCN, samples: Sequence[Sample], self_loop: float) -> HeldOut:
    """GCN's arg-max frontier vs the expected hit rate of a uniform pick vs candidate 0 (nearest)."""
    hits_gcn, hits_rand, hits_near = [], [], []
    with torch.no_grad():
        for s in samples:
            b = make_batch([s.graph], self_loop)
            p = model.predict(b.x, b.adj).numpy()[s.graph.frontier_nodes]
            hits_gcn.append(s.labels[int(np.argmax(p))])
            hits_rand.append(s.labels.mean())
            hits_near.append(s.labels[0])
    return HeldOut(len(samples), float(np.mean(hits_gcn)), float(np.mean(hits_rand)), float(np.mean(hits_near)))


def save_weights(model: GCN, meta: dict, path: Path | None = None) -> bytes:
    """Serialise (and write, when a path is given) the model with its metadata (explore.weights)."""
    return pack(FORMAT, {**meta, "hidden": model.lin1.out_features}, model.state_dict(), path)


def load_weights(path: Path, cfg: Config | None = None) -> tuple[GCN, dict]:
    """Load a weight file; raise ``WeightsError`` with one clear line when it does not fit."""
    meta, state, p = unpack(path, FORMAT, "GCN")
    if cfg is not None:
        check_meta(meta, (("self_loop_weight", cfg.graph.self_loop_weight), ("angle_feature", cfg.graph.angle_feature)),
                   "GCN", p, cfg.profile)
    model = GCN(int(meta.get("hidden", 1000)))
    load_state(model, state, "GCN", p)
    return model, meta


def shipped_weights(profile: str) -> Path:
    """The weights that ship inside the package for a profile."""
    return shipped(KIT, profile)


def full_graph_probability(model: GCN, cfg: Config, g: ExplorationGraph) -> np.ndarray:
    """``GCN.predict`` on the whole graph, at the frontier nodes: what ``FrontierScorer`` shortcuts."""
    with torch.no_grad():
        b = make_batch([g], cfg.graph.self_loop_weight)
        return model.predict(b.x, b.adj).numpy()[g.frontier_nodes]


def _scorer(model: GCN, cfg: Config) -> FrontierScorer:
    return FrontierScorer(model, cfg.graph.self_loop_weight)


KIT = LearnedModel("gcn", "GCN", load_weights, _scorer, output="probability", reference=full_graph_probability,
                   reference_label="full-graph forward")
"""The paper's GCN in the learned-policy kit (registered as ``gcn`` in explore.registry)."""


class GCNPolicy(GraphPolicy):
    """Arg-max of the predicted probability over frontier nodes."""

    kit = KIT
    name = "gcn"


def weights_meta(cfg: Config, tc: TrainConfig, extra: dict) -> dict:
    return {"profile": cfg.profile, "self_loop_weight": cfg.graph.self_loop_weight,
            "angle_feature": cfg.graph.angle_feature, "train": asdict(tc), **extra}
