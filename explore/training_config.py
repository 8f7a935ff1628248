"""The training settings of the learned models (``TrainConfig`` of the paper's GCN, ``GnnTrainConfig``
of the message-passing gnn): the one home of their defaults and bounds.

Light on purpose (no torch, no numpy): the command line declares its options with these defaults
without loading torch. Every field with a bound carries it in its metadata (``bound``: a predicate and
its words; ``option``: the command-line option that sets it); ``__post_init__`` refuses an impossible
value with a ValueError of one line naming the option (the harness turns it into its usage error).
``explore.gcn`` and ``explore.gnn`` re-export the classes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

LEGACY_FEATURE_SET = "gnn-features/1"
"""The input set of the weights shipped before issue 22: log traces, log distances, ages in steps / 100
and counts / 10 or / 100, which at 100 m reach 5-12 times their 40 m range."""
FRACTION_AGE_FEATURE_SET = "gnn-features/2"
"""The first bounded input set (issue 22, recipes g2-g7 of docs/gcn.md): as ``FEATURE_SET`` but with
ages as fractions of the trajectory (steps / (poses so far - 1)), which lose the absolute drift since
an observation; still read, so that weights trained on it run and can be compared."""
FEATURE_SET = "gnn-features/3"
"""The input set that new weights are trained with (issue 22): every input scale-free or bounded by
construction (``INPUT_BOUNDS``), so that it means the same on a 40 m and a 100 m map; ages in steps
as u / (1 + u), u = steps / 100, which keep their absolute meaning (docs/gcn.md, "Absolute ages")."""
BOUNDED_FEATURE_SETS = (FEATURE_SET, FRACTION_AGE_FEATURE_SET)
"""The input sets whose every input lies in ``INPUT_BOUNDS`` by construction."""
ACCEPTED_FEATURE_SETS = (FEATURE_SET, FRACTION_AGE_FEATURE_SET)
"""The input sets ``load_weights`` accepts and ``GnnTrainConfig`` trains on. The legacy set was dropped
when the shipped weights were retrained on ``FEATURE_SET`` (issue 22): a file declaring it is refused
with a line that says how to get new weights; its inputs are still computed (``graph_inputs``), for
models of one's own that read them (examples/rl-policy)."""

AT_LEAST_1 = (lambda v: v >= 1, ">= 1")
AT_LEAST_0 = (lambda v: v >= 0, ">= 0")
POSITIVE = (lambda v: math.isfinite(v) and v > 0, "> 0")
NON_NEGATIVE = (lambda v: math.isfinite(v) and v >= 0, ">= 0")


def bounded(default: Any, option: str, bound: tuple[Any, str] | None = None) -> Any:
    """A dataclass field with its default, the option that sets it and its bound (checked by ``check_bounds``)."""
    return field(default=default, metadata={"option": option, "bound": bound})


def check_bounds(obj: Any) -> None:
    """Refuse the first field of ``obj`` outside its bound: ValueError "<option> must be <what>, got <value>"."""
    for f in fields(obj):
        bound = f.metadata.get("bound")
        if bound is None:
            continue
        ok, what = bound
        v = getattr(obj, f.name)
        if not ok(v):
            shown = f"{v:g}" if isinstance(v, float) else repr(v) if isinstance(v, str) else str(v)
            raise ValueError(f"{f.metadata['option']} must be {what}, got {shown}")


@dataclass(frozen=True)
class TrainConfig:
    """The paper's schedule by default: 20 rounds of 32 graphs, 500 epochs on each."""

    rounds: int = bounded(20, "--rounds", AT_LEAST_1)
    batch_graphs: int = bounded(32, "--batch-graphs", AT_LEAST_1)
    epochs_per_round: int = bounded(500, "--epochs", AT_LEAST_1)
    lr: float = bounded(1e-3, "--lr", POSITIVE)
    positive_weight: float = bounded(21.0, "positive_weight", POSITIVE)
    hidden: int = bounded(1000, "--hidden", AT_LEAST_1)
    dropout: float = bounded(0.5, "dropout", (lambda v: 0 <= v < 1, "in [0, 1)"))
    loss_nodes: str = bounded("all", "--loss-nodes", (lambda v: v in ("all", "frontiers"), "all or frontiers"))
    """"all" nodes (labels of poses and landmarks are 0) or "frontiers" only."""
    seed: int = bounded(0, "--seed", AT_LEAST_0)

    def __post_init__(self) -> None:
        check_bounds(self)


@dataclass(frozen=True)
class GnnTrainConfig:
    hidden: int = bounded(32, "--hidden", AT_LEAST_1)
    layers: int = bounded(3, "layers", AT_LEAST_1)
    lr: float = bounded(2e-3, "--lr", POSITIVE)
    batch_decisions: int = bounded(64, "--batch-graphs", AT_LEAST_1)
    epochs: int = bounded(8, "--epochs", AT_LEAST_1)
    """Epochs of the first fit (teacher data); later DAgger rounds warm-start with ``epochs_warm``."""
    epochs_warm: int = bounded(3, "--epochs-warm", AT_LEAST_0)
    weight_decay: float = bounded(1e-5, "weight_decay", NON_NEGATIVE)
    tau: float = bounded(0.05, "--tau", POSITIVE)
    target_scale: str = bounded("decision", "--target-scale", (lambda v: v in ("decision", "fixed", "capped"),
                                                                "decision, fixed or capped"))
    """The unit of the listwise targets: "decision" (each decision's rewards min-max normalised, q ∝
    exp(normalised reward / tau), the shipped recipe) or "fixed" (q ∝ exp((r - r_max) / (tau * S)),
    S the median reward span of the teacher decisions, the stake weight's unit), so that a reward
    difference weighs the same in every decision, whatever its farthest candidate costs; or "capped"
    (the unit is the decision's own span where that is below S, else S: min-max in compact decisions,
    the fixed scale where a far candidate would squeeze the near ones together)."""
    critical_weight: float = bounded(1.0, "--critical-weight", POSITIVE)
    """Loss weight of a critical decision (EM rejects the nearest frontier) against 1 for the others."""
    stake_weight: float = bounded(10.0, "--stake-weight", NON_NEGATIVE)
    """Weight a decision by what the nearest frontier would cost there: 1 + stake_weight * (r_max - r_nearest)
    / S (raw EM rewards; S the median reward span r_max - r_min of the teacher decisions), times the critical
    weight; 0 weighs every decision alike (the weights shipped before). See ``decision_weights``; the
    default 10 is the shipped recipe (docs/gcn.md, "Stake-weighted loss")."""
    feature_set: str = bounded(FEATURE_SET, "feature_set",
                               (lambda v: v in ACCEPTED_FEATURE_SETS, " or ".join(ACCEPTED_FEATURE_SETS)))
    """The input set (``ACCEPTED_FEATURE_SETS``; ``LEGACY_FEATURE_SET``, that of the weights shipped before
    issue 22, is no longer trained on)."""
    distance_term: bool = bounded(False, "--distance-term", (lambda v: isinstance(v, bool), "true or false"))
    """The readout less a learned w >= 0 per 10 m of the frontier's distance (``explore.gnn.GNN``): a
    detour costs in proportion to its length at every map size, where the bounded distance input
    d / (d + 10 m) saturates; False (the default) is the readout of every file shipped so far."""
    distance_floor: float = bounded(0.0, "--distance-floor", NON_NEGATIVE)
    """With ``distance_term``: the learned weight is w = distance_floor + softplus(a), so that a metre of
    travel costs at least this many logit units per 10 m at every map size, however low the fit would
    set it; the rest of the network then learns the residual price against this floor. 0 (the
    default, and every file shipped so far) leaves w = softplus(a)."""
    regret_weight: float = bounded(0.0, "--regret-weight", NON_NEGATIVE)
    """λ of a second loss term: λ times the expected regret of the model's softmax over each decision's
    frontiers, Σ_f p_f (r_max - r_f) / S (raw EM rewards, S the median reward span of the teacher
    decisions), added to the decision's cross-entropy (and weighed with it). The cross-entropy alone
    rewards mass on the teacher's choice and charges mass elsewhere only through the normalisation, so a
    network that cannot tell the frontiers of a large map apart spreads its mass over far ones; this
    term charges each candidate by what it would cost. 0 (the default, and every file shipped so far)
    is the cross-entropy alone, bit for bit. See ``explore.gnn.listwise_loss``."""
    compare_readout: bool = bounded(False, "--compare-readout", (lambda v: isinstance(v, bool), "true or false"))
    """The readout also reads h_f - h_0, each frontier's state against the nearest frontier's
    (``explore.gnn.GNN``'s ``compare``); False (the default) is the readout of every file shipped so far."""
    size_balance: bool = bounded(False, "--size-balance", (lambda v: isinstance(v, bool), "true or false"))
    """Mixed-size DAgger: every map size's decisions weigh the same in all in each fit (each decision's
    weight scaled by W / (k * W_L), W the sum of all weights, W_L its size's and k the number of sizes;
    the sum is unchanged), so that the dataset's size, with its teacher data and the most maps per
    round, no longer carries most of the fit; False (the default, and every file shipped so far) weighs
    each decision alike whatever its map size. See ``explore.gnn.decision_weights``."""
    lr_decay: float = bounded(1.0, "lr_decay", (lambda v: math.isfinite(v) and 0 < v <= 1, "in (0, 1]"))
    """Cosine annealing within every fit: the learning rate falls from ``lr`` to ``lr * lr_decay`` at
    the fit's last step (each DAgger round restarts at ``lr``); 1 (the default, and the schedule of the
    shipped weights) keeps it constant. Tried at 0.1 (docs/gcn.md): no better in trials."""
    seed: int = bounded(0, "--seed", AT_LEAST_0)

    def __post_init__(self) -> None:
        check_bounds(self)
        why = distance_term_refusal(self.feature_set) if self.distance_term else None
        if why:
            raise ValueError(why)
        why = distance_floor_refusal(self.distance_term, self.distance_floor)
        if why:
            raise ValueError(why)


def distance_floor_refusal(distance_term: bool, floor: float) -> str | None:
    """Why a floor cannot go without the distance term it bounds, or None; the one rule for
    ``GnnTrainConfig`` and ``explore.gnn.GNN``."""
    if floor and not distance_term:
        return "--distance-floor is a floor of the distance term's weight; it needs --distance-term"
    return None


def distance_term_refusal(feature_set: str) -> str | None:
    """Why the readout's distance term cannot go with ``feature_set`` (it reads the bounded distances
    d / (d + 10 m) of ``BOUNDED_FEATURE_SETS``), or None; the one rule for ``GnnTrainConfig`` and
    ``explore.gnn.GNN``."""
    if feature_set in BOUNDED_FEATURE_SETS:
        return None
    return (f"--distance-term reads the distances d / (d + 10 m) of the input sets "
            f"{' or '.join(map(repr, BOUNDED_FEATURE_SETS))}, not {feature_set!r}")
