"""The ``gnn`` policy (issue 12): a message-passing network on the exploration graph, trained on its
own states (DAgger, EM labels) with a listwise loss over each decision's frontiers.

Why not the paper's GCN: two degree-normalised mean convolutions over the raw five features cannot
form the quantities EM's choice depends on (the *minimum* uncertainty over the poses that observed a
landmark, the age of its oldest observation, the current pose's uncertainty against that minimum),
and a landmark frontier does not see the current pose within two hops. This network keeps the same
graph (``explore.graph.build_graph``) and reads more off it:

* node inputs (``NODE_FEATURES``): node type, uncertainty and its contrast to the current pose's,
  distance, angle as cos/sin, occupancy, pose age, and for a landmark the min / max trace over its
  observer poses (against the current pose's) and the age of its oldest and newest observation;
  is-nearest for candidate 0; all standardised with training-set statistics stored in the weights;
* a graph context vector (``CONTEXT_FEATURES``: current / max / mean pose trace, shares) broadcast
  to every node and to the readout;
* edge inputs: edge type (odometry, measurement, nearest-frontier, frontier-landmark), length,
  time direction of an odometry edge;
* the input set ``FEATURE_SET`` (issue 22) is scale-free or bounded by construction
  (``INPUT_BOUNDS``: traces as s / (1 + s) and contrasts (s - s_c) / (s + s_c), ages as u / (1 + u)
  of u = steps / 100, distances as d / (d + 10 m), counts as shares), so that a network trained on
  40 m maps reads inputs of the same range on 100 m maps; weights of ``FRACTION_AGE_FEATURE_SET``
  (the same with ages as fractions of the trajectory) and of ``LEGACY_FEATURE_SET`` (log traces, ages
  in steps / 100, counts) still load and are evaluated with their own inputs;
* ``layers`` message-passing layers, each m_uv = ReLU(W h_u + V e_uv), aggregated by mean *and*
  max over the incoming edges, h_v <- h_v + ReLU(U [h_v, mean, max, ctx]) (a residual update);
* a readout at the frontier nodes only, MLP([h_f, x_f, ctx]) -> one logit, with ``distance_term``
  less w · d_f / 10 m (d_f the frontier's distance in metres, w = w_0 + softplus(a) >= w_0 learned with
  the rest, w_0 the ``distance_floor``, 0 unless asked), so that a metre of travel costs the same at
  every map size; with ``compare`` the readout also reads h_f - h_0, the frontier's state against the
  nearest frontier's (candidate 0), so that it scores a candidate against the default choice; the
  policy takes the arg-max, training uses a softmax over the frontiers of one decision (listwise
  cross-entropy against q ∝ exp(normalised EM reward / tau)).

Pure torch on CPU; no global random state (parameters come from a ``torch.Generator``). Weight
files are ``torch.save`` dictionaries with a format tag, the feature set, the profile and the
graph constants, checked on load.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numba
import numpy as np
import torch
from torch import nn

from explore.config import Config
from explore.em import normalise
from explore.graph import ExplorationGraph
from explore.learned import EMTeacher, GraphPolicy, LearnedModel, Sample
from explore.learned import shipped_weights as shipped
from explore.training_config import (
    ACCEPTED_FEATURE_SETS,
    BOUNDED_FEATURE_SETS,
    FEATURE_SET,
    FRACTION_AGE_FEATURE_SET,
    LEGACY_FEATURE_SET,
    GnnTrainConfig,
    distance_floor_refusal,
    distance_term_refusal,
)
from explore.weights import WeightsError, check_meta, load_state, pack, unpack

FORMAT = "explore-bench-gnn/1"
DISTANCE_SCALE = 10.0
"""Metres: the distances and edge lengths of ``FEATURE_SET`` are d / (d + 10 m), two sensor ranges of
the paper: a fixed unit, so that a metre costs the same at every map size (EM's path cost is per
metre), with resolution over the 2-40 m of most trips (0.17-0.8) and still below 1 at 100 m."""
LEGACY_NODE_FEATURES = (
    "is_landmark", "is_pose", "is_frontier", "is_current", "log_s1", "log_s1_minus_current",
    "log1p_distance", "cos_angle", "sin_angle", "occupancy", "age", "observer_min_log_s1_minus_current",
    "observer_max_log_s1_minus_current", "log1p_degree", "is_nearest", "newest_observation_age",
)
LEGACY_CONTEXT_FEATURES = (
    "log_s1_current", "log_s1_max_pose", "log_s1_mean_pose", "log_s1_min_pose", "log_s1_mean_landmark",
    "log_s1_max_landmark", "poses_per_100", "landmarks_per_10", "frontiers_per_10",
)
LEGACY_EDGE_FEATURES = ("odometry", "measurement", "nearest_frontier", "frontier_landmark", "log1p_length",
                        "forward")
AGE_SCALE = 100.0
"""Steps: the ages of ``FEATURE_SET`` are u / (1 + u) with u = steps / 100, a fixed unit (as the legacy
set's steps / 100), so that an age means the same drift at every map size, bounded below 1."""
# FEATURE_SET: sq(s) = s / (1 + s) of a trace s (m^2); ct(s, s_c) = (s - s_c) / (s + s_c) against the
# current pose's trace; ages u / (1 + u), u = steps / AGE_SCALE; degree over the graph's largest; lengths
# d / (d + DISTANCE_SCALE); counts as shares. Same positions as the legacy set. FRACTION_AGE_FEATURE_SET:
# the same, but ages as fractions of the trajectory (steps / (poses so far - 1)).
NODE_FEATURES = (
    "is_landmark", "is_pose", "is_frontier", "is_current", "sq_s1", "ct_s1_current",
    "distance_fraction", "cos_angle", "sin_angle", "occupancy", "age_bounded", "observer_min_ct_s1_current",
    "observer_max_ct_s1_current", "degree_fraction", "is_nearest", "newest_observation_age_bounded",
)
_AGES = (NODE_FEATURES.index("age_bounded"), NODE_FEATURES.index("newest_observation_age_bounded"))
FRACTION_AGE_NODE_FEATURES = tuple({"age_bounded": "age_fraction",
                                    "newest_observation_age_bounded": "newest_observation_age_fraction"}.get(n, n)
                                   for n in NODE_FEATURES)
CONTEXT_FEATURES = (
    "sq_s1_current", "sq_s1_max_pose", "sq_s1_mean_pose", "sq_s1_min_pose", "sq_s1_mean_landmark",
    "sq_s1_max_landmark", "observing_pose_fraction", "landmark_share", "frontier_share",
)
EDGE_FEATURES = ("odometry", "measurement", "nearest_frontier", "frontier_landmark", "length_fraction", "forward")
FEATURE_NAMES = {LEGACY_FEATURE_SET: (LEGACY_NODE_FEATURES, LEGACY_CONTEXT_FEATURES, LEGACY_EDGE_FEATURES),
                 FRACTION_AGE_FEATURE_SET: (FRACTION_AGE_NODE_FEATURES, CONTEXT_FEATURES, EDGE_FEATURES),
                 FEATURE_SET: (NODE_FEATURES, CONTEXT_FEATURES, EDGE_FEATURES)}
_SIGNED = {"ct_s1_current", "cos_angle", "sin_angle", "observer_min_ct_s1_current", "observer_max_ct_s1_current",
           "forward"}
INPUT_BOUNDS = {name: (-1.0 if name in _SIGNED else 0.0, 1.0)
                for fs in BOUNDED_FEATURE_SETS for names in FEATURE_NAMES[fs] for name in names}
"""The closed range every input of ``BOUNDED_FEATURE_SETS`` lies in by construction, whatever the map
size (tests/explore/test_gnn.py checks it on a real 100 m trial); the model card records it beside the
ranges met in training (``input_bounds``)."""
N_NODE, N_CTX, N_EDGE = len(NODE_FEATURES), len(CONTEXT_FEATURES), len(EDGE_FEATURES)
assert all(tuple(map(len, names)) == (N_NODE, N_CTX, N_EDGE) for names in FEATURE_NAMES.values())
_EPS = 1e-6
_DISTANCE = NODE_FEATURES.index("distance_fraction")
TRAVEL_RAW_INIT = 0.0
"""Start of the distance term's a (w = softplus(a) = ln 2 logit units per 10 m)."""


def travel_cost(u):
    """Distance in units of ``DISTANCE_SCALE`` from the input u = d / (d + DISTANCE_SCALE): u / (1 - u)
    (numpy or torch; exact up to float32 rounding, about 1e-6 m at 100 m)."""
    return u / (1.0 - u)


@dataclass(frozen=True)
class GraphInputs:
    """The network's view of one exploration graph: x (n, N_NODE), ctx (N_CTX,), directed edges
    src -> dst (2E,) with features e (2E, N_EDGE), frontier node indices (K,). Raw, not standardised."""

    x: np.ndarray
    ctx: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    e: np.ndarray
    frontier_nodes: np.ndarray

    @property
    def n_nodes(self) -> int:
        return int(self.x.shape[0])


@numba.njit(cache=True)
def _fill_inputs(n_l, n_p, a, b, logs1, nearest, age_scale, x, e, src, dst, deg):  # pragma: no cover - compiled
    """The combinatorial part of ``graph_inputs`` in one pass over the edges and one over the nodes:
    edge types and directions, the landmarks' observer statistics, degrees, ages in steps / ``age_scale``
    (exact arithmetic only; the logarithms and the angle's cos / sin are numpy's, filled in by the caller)."""
    n, n_e = x.shape[0], a.size
    cur = n_l + n_p - 1
    lc = logs1[cur]
    obs_min = np.full(n, np.inf)
    obs_max = np.full(n, -np.inf)
    first = np.full(n, n_p)
    last = np.full(n, -1)
    # (kind of a) * 3 + (kind of b) -> edge type; kinds 0 landmark, 1 pose, 2 frontier; types 0 odometry
    # (pose-pose), 1 measurement (pose-landmark), 2 frontier-pose, 3 frontier-landmark
    table = np.array([3, 1, 3, 1, 0, 2, 3, 2, 3])
    for k in range(n_e):
        u, w = a[k], b[k]
        ku = 0 if u < n_l else (1 if u < n_l + n_p else 2)
        kw = 0 if w < n_l else (1 if w < n_l + n_p else 2)
        t = table[ku * 3 + kw]
        deg[u] += 1
        deg[w] += 1
        src[k], dst[k], src[n_e + k], dst[n_e + k] = u, w, w, u
        e[k, t] = 1.0
        e[n_e + k, t] = 1.0
        if t == 0:
            d = np.float32(np.sign(w - u))  # +1 when the edge runs forward in time
            e[k, 5] = d
            e[n_e + k, 5] = -d
        elif t == 1:
            lm, ps = (u, w) if ku == 0 else (w, u)
            v = logs1[ps]
            obs_min[lm] = min(obs_min[lm], v)
            obs_max[lm] = max(obs_max[lm], v)
            first[lm] = min(first[lm], ps - n_l)
            last[lm] = max(last[lm], ps - n_l)
    for v in range(n):
        kv = 0 if v < n_l else (1 if v < n_l + n_p else 2)
        x[v, kv] = 1.0
        x[v, 4] = logs1[v]
        x[v, 5] = logs1[v] - lc
        if kv == 1:
            x[v, 10] = (n_p - 1 - (v - n_l)) / age_scale
        if last[v] >= 0:  # a landmark with an observation
            x[v, 10] = (n_p - 1 - first[v]) / age_scale
            x[v, 11] = obs_min[v] - lc
            x[v, 12] = obs_max[v] - lc
            x[v, 15] = (n_p - 1 - last[v]) / age_scale
    x[cur, 3] = 1.0
    if nearest >= 0:
        x[nearest, 14] = 1.0


def _sq(s):
    """s / (1 + s): a trace (m^2) mapped into [0, 1)."""
    return s / (1.0 + s)


def graph_inputs(g: ExplorationGraph, feature_set: str = FEATURE_SET) -> GraphInputs:
    """Node, context and edge inputs of ``feature_set`` read off the exploration graph (nothing else is
    needed). The edge and node bookkeeping is one compiled pass (``_fill_inputs``);
    tests/explore/test_gnn.py checks it against a plain numpy version, value for value."""
    if feature_set not in FEATURE_NAMES:
        raise ValueError(f"unknown gnn input set {feature_set!r} (known: {', '.join(FEATURE_NAMES)})")
    legacy = feature_set == LEGACY_FEATURE_SET
    n, n_l, n_p = g.n_nodes, g.n_landmarks, g.n_poses
    f = g.features.astype(np.float64)
    logs1 = np.log(np.maximum(f[:, 0], _EPS))
    edges = np.ascontiguousarray(g.edges, dtype=np.int64)
    n_e = edges.shape[0]
    x = np.zeros((n, N_NODE), dtype=np.float32)
    e = np.zeros((2 * n_e, N_EDGE), dtype=np.float32)
    src = np.empty(2 * n_e, dtype=np.int64)
    dst = np.empty(2 * n_e, dtype=np.int64)
    deg = np.zeros(n, dtype=np.int64)
    nearest = int(g.frontier_nodes[0]) if g.frontier_nodes.size else -1
    age_scale = float(max(n_p - 1, 1)) if feature_set == FRACTION_AGE_FEATURE_SET else AGE_SCALE
    _fill_inputs(n_l, n_p, edges[:, 0].copy(), edges[:, 1].copy(), logs1, nearest, age_scale, x, e, src, dst, deg)
    x[:, 7] = np.cos(f[:, 2])
    x[:, 8] = np.sin(f[:, 2])
    x[:, 9] = f[:, 3]
    cur = n_l + n_p - 1
    lc = logs1[cur]
    pl = logs1[n_l:n_l + n_p]
    ll = logs1[:n_l]
    n_f = g.frontier_nodes.size
    if legacy:
        x[:, 6] = np.log1p(f[:, 1])
        x[:, 13] = np.log1p(deg)
        lw = np.log1p(g.weights)
        ctx = np.array([lc, pl.max(), np.log(np.mean(np.exp(pl))), pl.min(),
                        np.log(np.mean(np.exp(ll))) if n_l else 0.0, ll.max() if n_l else 0.0,
                        n_p / 100.0, n_l / 10.0, n_f / 10.0])
    else:
        s1 = np.maximum(f[:, 0], _EPS)
        sc = s1[cur]
        x[:, 4] = _sq(s1)
        x[:, 5] = (s1 - sc) / (s1 + sc)
        # the landmarks' observer log differences (only landmarks have them): (s - s_c) / (s + s_c)
        x[:n_l, 11:13] = np.tanh(0.5 * x[:n_l, 11:13].astype(np.float64))
        x[:, 6] = f[:, 1] / (f[:, 1] + DISTANCE_SCALE)
        if feature_set == FEATURE_SET:  # u / (1 + u) of the ages in steps / AGE_SCALE
            ages = x[:, _AGES].astype(np.float64)
            x[:, _AGES] = ages / (1.0 + ages)
        x[:, 13] = deg / max(int(deg.max()) if n else 1, 1)
        w = g.weights.astype(np.float64)
        lw = w / (w + DISTANCE_SCALE)
        sp, sl = s1[n_l:n_l + n_p], s1[:n_l]
        observer = np.zeros(n, dtype=bool)
        observer[edges[e[:n_e, 1] == 1.0].max(1)] = True  # the pose end of every measurement edge
        observing = int(np.count_nonzero(observer))
        ctx = np.array([_sq(s1[cur]), _sq(sp.max()), _sq(sp.mean()), _sq(sp.min()),
                        _sq(sl.mean()) if n_l else 0.0, _sq(sl.max()) if n_l else 0.0,
                        observing / n_p, n_l / (n_l + n_p), n_f / (n_f + n_l) if n_f else 0.0])
    e[:n_e, 4] = lw
    e[n_e:, 4] = lw
    return GraphInputs(x, ctx.astype(np.float32), src, dst, e, g.frontier_nodes.astype(np.int64))


@dataclass(frozen=True)
class GnnBatch:
    """A disjoint union of graph inputs: x (N, F); ctx (G, C); src/dst (E,), e (E, FE) with the edges
    sorted by dst and in_degree (N,) the number of edges into each node (the segments); node_graph
    (N,); frontier (Fb,) node indices; frontier_graph (Fb,) decision index of each; target (Fb,)
    per-decision target distribution (zeros when unknown)."""

    x: torch.Tensor
    ctx: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    e: torch.Tensor
    in_degree: torch.Tensor
    node_graph: torch.Tensor
    frontier: torch.Tensor
    frontier_graph: torch.Tensor
    target: torch.Tensor


def collate(inputs: Sequence[GraphInputs], targets: Sequence[np.ndarray] | None = None) -> GnnBatch:
    sizes = np.array([g.n_nodes for g in inputs])
    off = np.concatenate([[0], np.cumsum(sizes)])[:-1]
    k = np.array([g.frontier_nodes.size for g in inputs])
    t = (torch.as_tensor(np.concatenate(targets), dtype=torch.float32) if targets is not None
         else torch.zeros(int(k.sum())))
    src = np.concatenate([g.src + o for g, o in zip(inputs, off)])
    dst = np.concatenate([g.dst + o for g, o in zip(inputs, off)])
    order = np.argsort(dst, kind="stable")
    return GnnBatch(
        torch.as_tensor(np.concatenate([g.x for g in inputs])),
        torch.as_tensor(np.stack([g.ctx for g in inputs])),
        torch.as_tensor(src[order]),
        torch.as_tensor(dst[order]),
        torch.as_tensor(np.concatenate([g.e for g in inputs])[order]),
        torch.as_tensor(np.bincount(dst, minlength=int(sizes.sum()))),
        torch.as_tensor(np.repeat(np.arange(len(inputs)), sizes)),
        torch.as_tensor(np.concatenate([g.frontier_nodes + o for g, o in zip(inputs, off)])),
        torch.as_tensor(np.repeat(np.arange(len(inputs)), k)),
        t,
    )


def _init_linear(lin: nn.Linear, gen: torch.Generator) -> nn.Linear:
    with torch.no_grad():
        bound = 1.0 / lin.in_features ** 0.5
        lin.weight.uniform_(-bound, bound, generator=gen)
        lin.bias.uniform_(-bound, bound, generator=gen)
    return lin


class GNN(nn.Module):
    """Message passing on the exploration graph with mean + max aggregation, edge inputs, a graph
    context vector and a frontier readout. ``forward`` returns one logit per frontier node.
    ``distance_term``: the readout less ``travel_weight`` per ``DISTANCE_SCALE`` metres of the
    frontier's distance (``travel_cost``), the weight learned (``GnnTrainConfig.distance_term``);
    ``distance_floor``: w = distance_floor + softplus(a) (``GnnTrainConfig.distance_floor``);
    ``compare``: the readout also reads h_f - h_0 (``GnnTrainConfig.compare_readout``)."""

    # the feature standardisation, registered as buffers (saved with the weights)
    x_mean: torch.Tensor
    x_std: torch.Tensor
    c_mean: torch.Tensor
    c_std: torch.Tensor

    def __init__(self, hidden: int = 32, layers: int = 3, generator: torch.Generator | None = None,
                 feature_set: str = FEATURE_SET, distance_term: bool = False, compare: bool = False,
                 distance_floor: float = 0.0) -> None:
        super().__init__()
        if feature_set not in FEATURE_NAMES:
            raise ValueError(f"unknown gnn input set {feature_set!r}")
        why = distance_term_refusal(feature_set) if distance_term else None
        if why:
            raise ValueError(why)
        why = distance_floor_refusal(distance_term, distance_floor)
        if why:
            raise ValueError(why)
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        self.hidden, self.layers, self.feature_set, self.compare = hidden, layers, feature_set, compare
        for name, size in (("x_mean", N_NODE), ("x_std", N_NODE), ("c_mean", N_CTX), ("c_std", N_CTX)):
            self.register_buffer(name, torch.zeros(size) if "mean" in name else torch.ones(size))
        h = hidden
        self.inp = _init_linear(nn.Linear(N_NODE + N_CTX, h), gen)
        self.msg = nn.ModuleList(_init_linear(nn.Linear(h, h), gen) for _ in range(layers))
        self.msg_e = nn.ModuleList(_init_linear(nn.Linear(N_EDGE, h), gen) for _ in range(layers))
        self.upd = nn.ModuleList(_init_linear(nn.Linear(3 * h + N_CTX, h), gen) for _ in range(layers))
        self.out1 = _init_linear(nn.Linear(h + N_NODE + N_CTX + (h if compare else 0), h), gen)
        self.out2 = _init_linear(nn.Linear(h, 1), gen)
        self.distance_term, self.distance_floor = distance_term, float(distance_floor)
        if distance_term:  # a constant start: the other parameters are those of a model without the term
            self.travel_raw = nn.Parameter(torch.tensor(TRAVEL_RAW_INIT))

    @property
    def travel_weight(self) -> float:
        """w of the distance term (logit units per ``DISTANCE_SCALE`` metres); 0 without it."""
        return float(self._travel(self.travel_raw.detach())) if self.distance_term else 0.0

    def _travel(self, raw: torch.Tensor) -> torch.Tensor:
        return self.distance_floor + nn.functional.softplus(raw)

    def set_standardisation(self, x_mean, x_std, c_mean, c_std) -> None:
        with torch.no_grad():
            for buf, v in ((self.x_mean, x_mean), (self.x_std, x_std), (self.c_mean, c_mean), (self.c_std, c_std)):
                buf.copy_(torch.as_tensor(np.asarray(v, dtype=np.float32)))

    def forward(self, b: GnnBatch) -> torch.Tensor:
        x = (b.x - self.x_mean) / self.x_std
        c = (b.ctx - self.c_mean) / self.c_std
        cn = c[b.node_graph]
        h = torch.relu(self.inp(torch.cat([x, cn], 1)))
        deg = b.in_degree.clamp_min(1).to(h.dtype).unsqueeze(1)
        for k in range(self.layers):
            m = torch.relu(self.msg[k](h)[b.src] + self.msg_e[k](b.e))
            # segments of the dst-sorted edges; messages are >= 0, so an empty max (-inf) becomes 0
            mean = torch.zeros_like(h).index_add_(0, b.dst, m) / deg
            mx = torch.segment_reduce(m, "max", lengths=b.in_degree, unsafe=True).clamp_min(0.0)
            h = h + torch.relu(self.upd[k](torch.cat([h, mean, mx, cn], 1)))
        f = b.frontier
        hf = h[f]
        parts = [hf, x[f], c[b.frontier_graph]]
        if self.compare:  # each decision's frontiers are contiguous and sorted by decision: its first is candidate 0
            parts.append(hf - hf[torch.searchsorted(b.frontier_graph, b.frontier_graph)])
        z = torch.relu(self.out1(torch.cat(parts, 1)))
        out = self.out2(z).squeeze(-1)
        if self.distance_term:
            out = out - self._travel(self.travel_raw) * travel_cost(b.x[f, _DISTANCE])
        return out


def listwise_loss(logits: torch.Tensor, b: GnnBatch, n_decisions: int,
                  weights: torch.Tensor | None = None, regrets: torch.Tensor | None = None,
                  regret_weight: float = 0.0) -> torch.Tensor:
    """Mean over decisions (weighted by ``weights`` (n_decisions,) when given) of the cross-entropy
    between the target distribution and the softmax of the logits over that decision's frontiers;
    with ``regrets`` (Fb,) (each frontier's (r_max - r_f) / S) and ``regret_weight`` λ > 0, each
    decision's term is the cross-entropy plus λ Σ_f p_f regret_f (``GnnTrainConfig.regret_weight``)."""
    g = b.frontier_graph
    mx = torch.full((n_decisions,), -torch.inf).scatter_reduce(0, g, logits.detach(), "amax", include_self=True)
    z = logits - mx[g]
    lse = torch.log(torch.zeros(n_decisions).index_add_(0, g, torch.exp(z)))
    logp = z - lse[g]
    ce = b.target * logp
    if regrets is not None and regret_weight > 0:  # the negative of each frontier's term, as ce is
        ce = ce - regret_weight * torch.exp(logp) * regrets
    if weights is None:
        return -ce.sum() / n_decisions
    return -(weights[g] * ce).sum() / weights.sum()


def target_distribution(rewards: np.ndarray, tau: float, scale: float | None = None,
                        capped: bool = False) -> np.ndarray:
    """q ∝ exp(normalised reward / tau) over one decision's candidates; with ``scale`` S (the
    ``target_scale`` "fixed" of ``GnnTrainConfig``), q ∝ exp((r - r_max) / (tau S)) on the raw rewards;
    ``capped`` (``target_scale`` "capped"): the unit is the decision's own span r_max - r_min where
    that is below S, else S (the sharper of the other two; min-max where the span is at most S)."""
    if scale is None:
        r = normalise(rewards) / tau
    else:
        r = np.asarray(rewards, dtype=float)
        span = float(np.ptp(r))
        unit = min(span, scale) if capped else scale
        r = r / (tau * unit) if unit > 0 else np.zeros_like(r)
    q = np.exp(r - r.max())
    return (q / q.sum()).astype(np.float32)


def reward_scale(samples: Sequence[Sample]) -> float:
    """S of ``GnnTrainConfig.stake_weight``: the median reward span r_max - r_min over decisions with
    more than one candidate (1 when there is none)."""
    spans = [float(np.ptp(s.rewards)) for s in samples if np.size(s.rewards) > 1]
    m = float(np.median(spans)) if spans else 0.0
    return m if m > 0 else 1.0


def decision_weights(samples: Sequence[Sample], tc: GnnTrainConfig, scale: float,
                     sizes: Sequence[float] | None = None) -> list[float] | None:
    """One loss weight per decision: ``critical_weight`` for a critical decision (EM rejects the
    nearest frontier, candidate 0), times 1 + ``stake_weight`` * (r_max - r_nearest) / ``scale``.
    The listwise loss sees normalised rewards only, so without the stake a decision in which the
    nearest frontier loses 1 % of the span weighs as much as one in which it loses all of it; on the
    learner's own states the few decisions with a large stake carry most of the regret (docs/gcn.md).
    With ``tc.size_balance`` and ``sizes`` (the map size of each decision), each weight is then scaled
    by W / (k * W_L), W the sum of all weights, W_L that of the decisions of its size L and k the
    number of sizes: every size weighs W / k in all, and the sum stays W (one size: unchanged). None
    when every weight is 1 (no critical or stake weight, no balance asked)."""
    balance = sizes if tc.size_balance else None
    if tc.critical_weight == 1.0 and tc.stake_weight == 0.0 and balance is None:
        return None
    out = []
    for s in samples:
        r = np.asarray(s.rewards, dtype=float)
        w = tc.critical_weight if s.labels[0] == 0 else 1.0
        out.append(w * (1.0 + tc.stake_weight * float(r.max() - r[0]) / scale))
    if balance is not None:
        if len(balance) != len(out):
            raise ValueError(f"{len(balance)} map sizes for {len(out)} decisions")
        per_size: dict[float, float] = {}
        for w, size in zip(out, balance):
            per_size[float(size)] = per_size.get(float(size), 0.0) + w
        total, k = sum(out), len(per_size)
        if k > 1:
            out = [w * total / (k * per_size[float(size)]) for w, size in zip(out, balance)]
    return out


def standardisation(inputs: Sequence[GraphInputs]) -> tuple[np.ndarray, ...]:
    x = np.concatenate([g.x for g in inputs]).astype(np.float64)
    c = np.stack([g.ctx for g in inputs]).astype(np.float64)
    xs, cs = x.std(0), c.std(0)
    return x.mean(0), np.where(xs > 1e-6, xs, 1.0), c.mean(0), np.where(cs > 1e-6, cs, 1.0)


def new_model(tc: GnnTrainConfig, inputs: Sequence[GraphInputs]) -> GNN:
    gen = torch.Generator().manual_seed(tc.seed)
    model = GNN(tc.hidden, tc.layers, gen, tc.feature_set, tc.distance_term, tc.compare_readout, tc.distance_floor)
    model.set_standardisation(*standardisation(inputs))
    return model


def fit(model: GNN, inputs: Sequence[GraphInputs], targets: Sequence[np.ndarray], tc: GnnTrainConfig, epochs: int,
        seed: int, progress: Callable[[int, int, float], None] | None = None,
        weights: Sequence[float] | None = None, regrets: Sequence[np.ndarray] | None = None) -> list[float]:
    """Adam on shuffled mini-batches of decisions (``weights``: one loss weight per decision;
    ``regrets``: each decision's (r_max - r_f) / S per frontier, for ``tc.regret_weight``), the
    learning rate annealed from ``tc.lr`` to ``tc.lr * tc.lr_decay`` over the fit (cosine; constant
    when ``lr_decay`` is 1); returns the mean loss of every epoch. The order comes from
    ``numpy.random.default_rng(seed)``: the same call gives the same weights."""
    if tc.regret_weight > 0 and regrets is None:
        raise ValueError("regret_weight > 0 needs each decision's regrets")
    w_all = None if weights is None else torch.as_tensor(np.asarray(weights, dtype=np.float32))
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    n = len(inputs)
    per_epoch = -(-n // tc.batch_decisions)
    steps, low = epochs * per_epoch, tc.lr * tc.lr_decay
    losses = []
    model.train()
    for ep in range(epochs):
        order = rng.permutation(n)
        total = 0.0
        for i in range(per_epoch):
            pick = order[i * tc.batch_decisions:(i + 1) * tc.batch_decisions]
            b = collate([inputs[j] for j in pick], [targets[j] for j in pick])
            if tc.lr_decay != 1.0 and steps > 1:
                t = (ep * per_epoch + i) / (steps - 1)
                for group in opt.param_groups:
                    group["lr"] = low + 0.5 * (tc.lr - low) * (1.0 + math.cos(math.pi * t))
            opt.zero_grad()
            reg = (torch.as_tensor(np.concatenate([regrets[j] for j in pick]), dtype=torch.float32)
                   if regrets is not None and tc.regret_weight > 0 else None)  # read only when λ > 0
            loss = listwise_loss(model(b), b, len(pick), None if w_all is None else w_all[torch.as_tensor(pick)],
                                 reg, tc.regret_weight)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(pick)
        losses.append(total / n)
        if progress is not None:
            progress(ep + 1, epochs, losses[-1])
    model.eval()
    return losses


def receptive_field(gi: GraphInputs, hops: int) -> GraphInputs:
    """The subgraph induced by the nodes within ``hops`` edges of a frontier node. With ``hops`` equal
    to the number of layers the frontier logits are exactly those of the whole graph (a node at
    distance d needs its inputs up to layer L - d, which depend only on nodes within L hops; every
    node closer than L keeps all its edges, so the mean's degree is unchanged). Checked in a test."""
    keep = np.zeros(gi.n_nodes, dtype=bool)
    keep[gi.frontier_nodes] = True
    for _ in range(hops):
        keep[gi.dst[keep[gi.src]]] = True
    if keep.all():
        return gi
    nodes = np.flatnonzero(keep)
    pos = np.full(gi.n_nodes, -1, dtype=np.int64)
    pos[nodes] = np.arange(nodes.size)
    sel = keep[gi.src] & keep[gi.dst]
    return GraphInputs(gi.x[nodes], gi.ctx, pos[gi.src[sel]], pos[gi.dst[sel]], gi.e[sel], pos[gi.frontier_nodes])


@numba.njit(cache=True)
def _aggregate(hw, e, we, be, src, ptr, mean, mx):  # pragma: no cover - compiled
    """One layer's messages and their mean and max, fused: for every node v and its incoming edges j
    (``ptr[v]:ptr[v+1]`` of the dst-sorted edges), m_j = max(hw[src[j]] + e[j] @ we + be, 0);
    ``mean[v]`` and ``mx[v]`` (zeros in, float32) receive the mean and the max of the m_j (0 for no
    edge, as in ``GNN.forward``). Edge inputs are mostly one-hot, so their zero entries are skipped."""
    n, h = mean.shape
    nf = e.shape[1]
    row = np.empty(h, dtype=np.float32)
    for v in range(n):
        a, b = ptr[v], ptr[v + 1]
        if b == a:
            continue
        for j in range(a, b):
            s = src[j]
            for k in range(h):
                row[k] = hw[s, k] + be[k]
            for f in range(nf):
                ef = e[j, f]
                if ef != 0.0:
                    for k in range(h):
                        row[k] += ef * we[f, k]
            for k in range(h):
                val = max(row[k], np.float32(0.0))
                mean[v, k] += val
                mx[v, k] = max(mx[v, k], val)
        inv = np.float32(1.0) / np.float32(b - a)
        for k in range(h):
            mean[v, k] *= inv


class NumpyScorer:
    """The forward pass of a trained ``GNN`` in numpy (float32) for one graph: the same arithmetic as
    ``GNN.forward`` (checked in a test) without torch's per-operation cost, which dominates on
    graphs of a few hundred nodes. Evaluated on the frontiers' receptive field. The messages and their
    mean / max are one compiled loop per layer (``_aggregate``)."""

    def __init__(self, model: GNN) -> None:
        def wb(lin: Any) -> tuple[np.ndarray, np.ndarray]:
            return lin.weight.detach().numpy().T.astype(np.float32).copy(), lin.bias.detach().numpy().astype(np.float32)

        self.layers, self.h, self.feature_set = model.layers, model.hidden, model.feature_set
        self.xm, self.xs = model.x_mean.numpy().copy(), model.x_std.numpy().copy()
        self.cm, self.cs = model.c_mean.numpy().copy(), model.c_std.numpy().copy()
        h, fn = self.h, N_NODE
        w, self.b_in = wb(model.inp)
        self.w_in_x, self.w_in_c = w[:fn], w[fn:]
        # per layer: node weights, edge weights, and the two biases summed (they enter every message)
        self.msg = []
        for m, me in zip(model.msg, model.msg_e):
            (wm, bm), (we, be) = wb(m), wb(me)
            self.msg.append((wm, we, bm + be))
        self.upd = []
        for u in model.upd:
            w, b = wb(u)
            self.upd.append((np.ascontiguousarray(w[:3 * h]), w[3 * h:], b))  # [h, mean, max] rows; context rows
        w, self.b_o1 = wb(model.out1)
        fc = h + fn + N_CTX
        self.w_o1_h, self.w_o1_x, self.w_o1_c = w[:h], w[h:h + fn], w[h + fn:fc]
        self.w_o1_d = w[fc:] if model.compare else None
        w2, b2 = wb(model.out2)
        self.w_o2, self.b_o2 = w2[:, 0], float(b2[0])
        self.travel_weight = model.travel_weight
        # load (or compile, the first time on a machine) both kernels now, not in the first decision
        z = np.zeros((1, h), dtype=np.float32)
        one = np.zeros(1, dtype=np.int64)
        _aggregate(z, np.zeros((1, N_EDGE), dtype=np.float32), self.msg[0][1], self.b_in, one,
                   np.array([0, 1], dtype=np.int64), z.copy(), z.copy())
        _fill_inputs(1, 1, one, one, np.zeros(2), -1, 1.0, np.zeros((2, N_NODE), dtype=np.float32),
                     np.zeros((2, N_EDGE), dtype=np.float32), np.zeros(2, dtype=np.int64), np.zeros(2, dtype=np.int64),
                     np.zeros(2, dtype=np.int64))

    def __call__(self, g: ExplorationGraph) -> np.ndarray:
        return self.score_inputs(graph_inputs(g, self.feature_set))

    def score_inputs(self, inputs: GraphInputs) -> np.ndarray:
        """One logit per frontier (K,) from the graph's inputs of this model's input set
        (``self.feature_set``; e.g. a Gymnasium observation made with ``features=`` that set)."""
        gi = receptive_field(inputs, self.layers)
        n, hid = gi.n_nodes, self.h
        x = (gi.x - self.xm) / self.xs
        c = (gi.ctx - self.cm) / self.cs
        order = np.argsort(gi.dst, kind="stable")
        src, e = gi.src[order], np.ascontiguousarray(gi.e[order])
        ptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(gi.dst, minlength=n), out=ptr[1:])
        h = np.maximum(x @ self.w_in_x + (c @ self.w_in_c + self.b_in), 0.0)
        for k in range(self.layers):
            wm, we, bias = self.msg[k]
            u_hmm, u_c, u_b = self.upd[k]
            mean = np.zeros((n, hid), dtype=np.float32)
            mx = np.zeros((n, hid), dtype=np.float32)
            _aggregate(h @ wm, e, we, bias, src, ptr, mean, mx)
            h = h + np.maximum(np.concatenate([h, mean, mx], 1) @ u_hmm + (c @ u_c + u_b), 0.0)
        f = gi.frontier_nodes
        hf = h[f]
        pre = hf @ self.w_o1_h + x[f] @ self.w_o1_x + (c @ self.w_o1_c + self.b_o1)
        if self.w_o1_d is not None:
            pre += (hf - hf[0]) @ self.w_o1_d
        z = np.maximum(pre, 0.0)
        out = (z @ self.w_o2 + self.b_o2).astype(float)
        if self.travel_weight:
            out -= self.travel_weight * travel_cost(gi.x[f, _DISTANCE].astype(float))
        return out


def scores(model: GNN, g: ExplorationGraph) -> np.ndarray:
    """One logit per frontier candidate of the graph (torch, on the frontiers' receptive field)."""
    with torch.inference_mode():
        return model(collate([receptive_field(graph_inputs(g, model.feature_set), model.layers)])).numpy().astype(float)


def save_weights(model: GNN, meta: dict, path: Path | None = None) -> bytes:
    # files without these options stay as they were
    extra = {**({"distance_term": True} if model.distance_term else {}), **({"compare": True} if model.compare else {}),
             **({"distance_floor": model.distance_floor} if model.distance_floor else {})}
    return pack(FORMAT, {**meta, "feature_set": model.feature_set, "hidden": model.hidden, "layers": model.layers,
                         **extra}, model.state_dict(), path)


def load_weights(path: Path, cfg: Config | None = None,
                 accepted: Sequence[str] = ACCEPTED_FEATURE_SETS) -> tuple[GNN, dict]:
    """Load a weight file; ``WeightsError`` (one line) when it is missing, corrupt, or made for
    another model, profile or graph constants, or for an input set not in ``accepted`` (a known
    older one: the line says how to get new weights)."""
    meta, state, p = unpack(path, FORMAT, "GNN")
    fs = meta.get("feature_set")
    if fs not in accepted:
        if fs in FEATURE_NAMES:
            raise WeightsError(f"GNN weights {p} use the input set {fs!r}, which this code no longer reads (it needs "
                               f"{' or '.join(map(repr, accepted))}); train new ones with `explore-bench dataset` and "
                               f"`explore-bench train DATASET --model gnn` (docs/gcn.md), or use the shipped weights")
        raise WeightsError(f"GNN weights {p} use feature set {fs!r}, this code reads {', '.join(map(repr, accepted))}")
    if cfg is not None:
        check_meta(meta, (("profile", cfg.profile), ("angle_feature", cfg.graph.angle_feature),
                          ("odometry_edge_epsilon", cfg.graph.odometry_edge_epsilon)), "GNN", p, cfg.profile)
    try:
        model = GNN(int(meta.get("hidden", 32)), int(meta.get("layers", 3)), feature_set=str(fs),
                    distance_term=bool(meta.get("distance_term", False)), compare=bool(meta.get("compare", False)),
                    distance_floor=float(meta.get("distance_floor", 0.0)))
    except (TypeError, ValueError) as exc:
        raise WeightsError(f"GNN weights {p} do not match the model: {str(exc).splitlines()[0]}") from None
    load_state(model, state, "GNN", p)
    return model, meta


def input_ranges(inputs: Iterable[GraphInputs], feature_set: str = FEATURE_SET) -> dict[str, list[float]]:
    """[min, max] of every node, context and edge input (inputs of ``feature_set``) over ``inputs``
    (for the model card; one pass, nothing concatenated); {} when there is none."""
    lo = [np.full(k, np.inf) for k in (N_NODE, N_CTX, N_EDGE)]
    hi = [np.full(k, -np.inf) for k in (N_NODE, N_CTX, N_EDGE)]
    for gi in inputs:
        for j, a in enumerate((gi.x, gi.ctx[None], gi.e)):
            if a.shape[0]:
                lo[j] = np.minimum(lo[j], a.min(0))
                hi[j] = np.maximum(hi[j], a.max(0))
    if not np.isfinite(lo[1]).all():
        return {}
    out = {}
    for names, a, b in zip(FEATURE_NAMES[feature_set], lo, hi):
        for name, u, v in zip(names, a, b):
            out[name] = [round(float(u), 4), round(float(v), 4)] if np.isfinite(u) else []
    return out


def input_bounds(feature_set: str) -> dict[str, list[float]] | None:
    """The bounds (``INPUT_BOUNDS``) of every input of ``feature_set`` for the model card, or None for a
    set without them (the legacy one)."""
    if feature_set not in BOUNDED_FEATURE_SETS:
        return None
    return {name: list(INPUT_BOUNDS[name]) for names in FEATURE_NAMES[feature_set] for name in names}


def weights_meta(cfg: Config, tc: GnnTrainConfig, extra: dict) -> dict:
    return {"profile": cfg.profile, "angle_feature": cfg.graph.angle_feature,
            "odometry_edge_epsilon": cfg.graph.odometry_edge_epsilon, "train": asdict(tc), **extra}


def shipped_weights(profile: str) -> Path:
    return shipped(KIT, profile)


def torch_scores(model: GNN, cfg: Config, g: ExplorationGraph) -> np.ndarray:
    """``scores`` in the kit's ``reference`` signature: the torch forward ``NumpyScorer`` shortcuts."""
    return scores(model, g)


def _scorer(model: GNN, cfg: Config) -> NumpyScorer:
    return NumpyScorer(model)


KIT = LearnedModel("gnn", "GNN", load_weights, _scorer, output="logit", reference=torch_scores,
                   reference_label="torch forward")
"""The gnn in the learned-policy kit (registered as ``gnn`` in explore.registry)."""


class GNNPolicy(GraphPolicy):
    """Arg-max of the network's logit over the frontier candidates. Weights: the ``weights``
    argument, else ``cfg.graph.weights`` (the run's ``--weights``), else the shipped file."""

    kit = KIT
    name = "gnn"


DaggerPolicy = EMTeacher
"""A DAgger rollout: the EM teacher of explore.learned with a learner (``learner=None``: the pure
teacher)."""
