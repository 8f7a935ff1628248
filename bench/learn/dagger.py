"""Train the ``gnn`` policy with DAgger on a teacher dataset, and judge learned policies where they act.

Layout of the work folder (``<out stem>.dagger`` beside the weight file; every file is written to a
temporary name and renamed, so an interrupted ``train`` is resumed by running the same command):

* ``model_0.pt``: fitted on the teacher decisions of the training maps of the dataset;
* ``round_k/`` (k = 1..R): the learner ``model_{k-1}`` rolled out on fresh training maps (TRAIN seed
  domain, map indices k * 100000 + i), the EM teacher acting with probability beta_k; every visited
  decision labelled by EM; ``model_k.pt``: ``model_{k-1}`` fitted further on all data so far;
* ``heldout_gnn/``, ``heldout_gcn/``: the final gnn and the shipped gcn rolled out alone (beta 0) on
  the held-out maps of the dataset, every decision labelled by EM: the learner-state test sets.

A rollout folder records what made it (profile, map size, seed, learner weights' digest, beta) and
refuses to be resumed by anything else.
"""

from __future__ import annotations

import hashlib
import math
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bench.files import atomic_path, atomic_write_json, atomic_write_text, read_json
from bench.learn.dataset import DatasetSpec, MapJob, load_dataset, map_path, read_samples, run_maps
from bench.learn.training import split_maps
from bench.worker import set_torch_threads
from explore.config import make_config

ROLLOUT_FORMAT = "explore-bench-dagger-rollout/1"
ROUND_STRIDE = 100_000

Progress = Callable[[str, int, int, str], None]


@dataclass(frozen=True)
class DaggerConfig:
    rounds: int = 3
    maps_per_round: int = 100
    beta: float = 0.5
    """Teacher-control probability of round 1, falling linearly to 0 in the last round."""
    heldout_fraction: float = 0.1
    workers: int = 1

    def beta_of(self, k: int) -> float:
        if self.rounds <= 1:
            return 0.0 if self.rounds == 1 else self.beta
        return self.beta * (self.rounds - k) / (self.rounds - 1)


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


class _GcnLearner:
    """The shipped paper GCN behind the ``score_graph`` interface of ``DaggerPolicy``."""

    def __init__(self, cfg, weights: Path) -> None:
        from explore.gcn import FrontierScorer, load_weights

        model, _ = load_weights(weights, cfg)
        self.scorer = FrontierScorer(model, cfg.graph.self_loop_weight)

    def score_graph(self, g):
        return self.scorer(g)


@dataclass(frozen=True)
class RolloutJob(MapJob):
    """One training map driven by the learner (the EM teacher takes control with probability
    ``beta``), every visited decision labelled by EM: a map job of bench.learn.dataset, so it runs on the
    shared executors."""

    kind: str = "gnn"
    weights: str = ""
    beta: float = 0.0

    def policy(self, cfg, seeds):
        from explore.gnn import DaggerPolicy, GNNPolicy

        if self.kind == "gnn":  # the learner's rng is its own stream, like every policy's (it draws nothing today)
            learner: GNNPolicy | _GcnLearner = GNNPolicy(cfg, seeds.policy_rng("gnn"), self.weights)
        else:
            learner = _GcnLearner(cfg, Path(self.weights))
        return DaggerPolicy(cfg, seeds.policy_rng("dagger"), learner, self.beta)


def rollouts(folder: Path, indices: Sequence[int], meta: dict, kind: str, weights: Path, beta: float,
             workers: int = 1, progress: Progress | None = None, stage: str = "rollout") -> list[list]:
    """Roll the learner out on the given training-domain maps (resumable, parallel); return the
    samples of every map in index order."""
    folder.mkdir(parents=True, exist_ok=True)
    info = {"format": ROLLOUT_FORMAT, "profile": meta["profile"], "map_size": meta["map_size"],
            "seed": meta["seed"], "learner": kind, "weights_sha256": digest(weights), "beta": beta}
    info_path = folder / "rollout.json"
    if info_path.exists():
        old = read_json(info_path)
        if old != info:
            raise ValueError(f"{folder} holds rollouts of another learner or spec ({old}); delete it or use "
                             f"another --out")
    else:
        atomic_write_json(info_path, info)
    todo = [i for i in indices if not map_path(folder, i).exists()]
    spec = DatasetSpec(meta["profile"], float(meta["map_size"]), int(meta["seed"]))
    jobs = [RolloutJob(spec, i, str(folder), kind, str(weights), beta) for i in todo]
    cb = (lambda done, total, _decisions: progress(stage, done, total, "")) if progress else None
    summary = run_maps(jobs, len(indices) - len(todo), len(indices), workers, cb)
    if summary["failed"]:
        index, error = summary["failed"][0]
        raise ValueError(f"the rollout of training map {index} failed: {error}")
    return [read_samples(map_path(folder, i)) for i in indices]


def decision_measures(samples: Sequence, choose: Callable | None) -> dict:
    """Top-1 label rate, mean regret r_max - r_chosen (raw EM reward) and its normalised form, and
    critical-decision recall (critical: EM rejects the nearest frontier, i.e. candidate 0 has label
    0; recall: a label-1 frontier was chosen) of a chooser graph -> candidate index. ``choose=None``
    is the expected figure of a uniformly random candidate."""
    top1, regret, nregret, crit_hit = [], [], [], []
    for s in samples:
        r, lab = np.asarray(s.rewards, dtype=float), np.asarray(s.labels)
        span = r.max() - r.min()
        if choose is None:
            hit, reg = float(lab.mean()), float(r.max() - r.mean())
        else:
            c = int(choose(s.graph))
            hit, reg = float(lab[c]), float(r.max() - r[c])
        top1.append(hit)
        regret.append(reg)
        nregret.append(reg / span if span > 0 else 0.0)
        if lab[0] == 0:
            crit_hit.append(hit)
    n = len(samples)
    return {"decisions": n, "top1_label_rate": float(np.mean(top1)) if n else float("nan"),
            "mean_regret": float(np.mean(regret)) if n else float("nan"),
            "mean_normalised_regret": float(np.mean(nregret)) if n else float("nan"),
            "critical_decisions": len(crit_hit),
            "critical_recall": float(np.mean(crit_hit)) if crit_hit else float("nan")}


def _gnn_chooser(model):
    from explore.gnn import scores

    return lambda g: int(np.argmax(scores(model, g)))


def _gcn_chooser(cfg, weights: Path):
    learner = _GcnLearner(cfg, weights)
    return lambda g: int(np.argmax(learner.score_graph(g)))


def _fit_round(model, samples, tc, epochs: int, seed: int, progress: Progress | None, stage: str,
               scale: float) -> list[float]:
    """One fit on ``samples``, each decision weighted by ``explore.gnn.decision_weights`` (``scale``:
    the reward scale S of the teacher decisions, the same in every round)."""
    from explore.gnn import decision_weights, fit, graph_inputs, target_distribution

    inputs = [graph_inputs(s.graph) for s in samples]
    targets = [target_distribution(s.rewards, tc.tau) for s in samples]
    weights = decision_weights(samples, tc, scale)
    cb = (lambda e, n, loss: progress(stage, e, n, f"loss {loss:.4f}")) if progress else None
    return fit(model, inputs, targets, tc, epochs, seed, cb, weights)


def _atomic_save(model, meta: dict, path: Path) -> None:
    from explore.gnn import save_weights

    with atomic_path(path) as tmp:
        save_weights(model, meta, tmp)


def train_gnn(data: Path, out: Path, tc, dc: DaggerConfig, progress: Progress | None = None,
              gcn_weights: Path | None = None) -> dict:
    """Round 0 on the dataset's teacher decisions, then ``dc.rounds`` DAgger rounds; write ``out``
    and its card (``.card.json``, ``.card.md``); evaluate on the held-out maps (teacher states and
    learner states) the gnn, the gcn (``gcn_weights``, default the shipped weights of the profile,
    skipped when they do not load) and the nearest frontier. Returns the card."""
    import torch

    from explore.gcn import shipped_weights as gcn_shipped
    from explore.gnn import graph_inputs, load_weights, new_model, reward_scale, weights_meta
    from explore.weights import WeightsError

    set_torch_threads(torch)
    meta, per_map = load_dataset(data)
    cfg = make_config(meta["profile"], meta["map_size"])
    train_maps, held_maps = split_maps(len(per_map), dc.heldout_fraction)
    data_samples = [s for i in train_maps for s in per_map[i]]
    held_teacher = [s for i in held_maps for s in per_map[i]]
    if not data_samples:
        raise ValueError(f"{data} has no training decisions")
    work = out.parent / f"{out.stem}.dagger"
    work.mkdir(parents=True, exist_ok=True)
    # critical_weight 1 (unweighted) and lr_decay 1 (constant) are left out, so that work folders made
    # before these options resume with them
    train_spec = {k: v for k, v in asdict(tc).items() if not (k in ("critical_weight", "lr_decay") and v == 1.0)}
    scale = reward_scale(data_samples)
    spec = {"dataset": {k: meta[k] for k in ("profile", "map_size", "seed")}, "dataset_maps": len(per_map),
            "train": train_spec, "dagger": {k: v for k, v in asdict(dc).items() if k != "workers"}}
    spec_path = work / "spec.json"
    if spec_path.exists() and read_json(spec_path) != spec:
        raise ValueError(f"{work} holds a DAgger run with other settings ({spec_path}); delete the folder "
                         f"to start again, or use another --out")
    atomic_write_json(spec_path, spec)
    base_meta = weights_meta(cfg, tc, {})
    t_start = time.perf_counter()
    times: dict[str, float] = {}
    losses: dict[str, list[float]] = {}
    rounds_info = []
    samples = list(data_samples)
    model_path = work / "model_0.pt"
    if model_path.exists():
        model, m = load_weights(model_path, cfg)
        losses["0"] = m.get("losses", [])
    else:
        t0 = time.perf_counter()
        model = new_model(tc, [graph_inputs(s.graph) for s in samples])
        losses["0"] = _fit_round(model, samples, tc, tc.epochs, tc.seed, progress, "fit 0", scale)
        times["fit_0_s"] = time.perf_counter() - t0
        _atomic_save(model, {**base_meta, "losses": losses["0"]}, model_path)
    for k in range(1, dc.rounds + 1):
        t0 = time.perf_counter()
        beta = dc.beta_of(k)
        idx = [k * ROUND_STRIDE + i for i in range(dc.maps_per_round)]
        new = rollouts(work / f"round_{k}", idx, meta, "gnn", model_path, beta, dc.workers, progress, f"rollout {k}")
        new_s = [s for m in new for s in m]
        times[f"rollout_{k}_s"] = time.perf_counter() - t0
        samples += new_s
        rounds_info.append({"round": k, "beta": beta, "maps": len(idx), "decisions": len(new_s),
                            "critical_fraction": float(np.mean([s.labels[0] == 0 for s in new_s])) if new_s else 0.0})
        model_path = work / f"model_{k}.pt"
        if model_path.exists():
            model, m = load_weights(model_path, cfg)
            losses[str(k)] = m.get("losses", [])
        else:
            t0 = time.perf_counter()
            losses[str(k)] = _fit_round(model, samples, tc, tc.epochs_warm, tc.seed + k, progress, f"fit {k}",
                                         scale)
            times[f"fit_{k}_s"] = time.perf_counter() - t0
            _atomic_save(model, {**base_meta, "losses": losses[str(k)]}, model_path)
    train_time = time.perf_counter() - t_start
    # evaluation on the held-out maps
    evaluation: dict = {}
    if held_maps:
        t0 = time.perf_counter()
        learner = [s for m in rollouts(work / "heldout_gnn", held_maps, meta, "gnn", model_path, 0.0, dc.workers,
                                       progress, "held-out gnn") for s in m]
        gnn_choose = _gnn_chooser(model)
        evaluation["gnn"] = {"teacher_states": decision_measures(held_teacher, gnn_choose),
                             "own_states": decision_measures(learner, gnn_choose)}
        evaluation["nearest"] = {"teacher_states": decision_measures(held_teacher, lambda g: 0),
                                 "gnn_states": decision_measures(learner, lambda g: 0)}
        evaluation["random"] = {"teacher_states": decision_measures(held_teacher, None),
                                "gnn_states": decision_measures(learner, None)}
        gw = Path(gcn_weights) if gcn_weights else gcn_shipped(cfg.profile)
        try:
            gcn_choose = _gcn_chooser(cfg, gw)
        except WeightsError as exc:
            evaluation["gcn"] = {"skipped": str(exc)}
        else:
            gl = [s for m in rollouts(work / "heldout_gcn", held_maps, meta, "gcn", gw, 0.0, dc.workers, progress,
                                      "held-out gcn") for s in m]
            evaluation["gcn"] = {"weights": gw.name, "weights_sha256": digest(gw),
                                 "teacher_states": decision_measures(held_teacher, gcn_choose),
                                 "own_states": decision_measures(gl, gcn_choose)}
            evaluation["nearest"]["gcn_states"] = decision_measures(gl, lambda g: 0)
        times["evaluation_s"] = time.perf_counter() - t0
    card = {
        "model": "gnn",
        "dataset": {**meta, "folder": data.name, "maps": len(per_map), "train_maps": len(train_maps),
                    "heldout_maps": len(held_maps), "train_decisions": len(data_samples),
                    "heldout_decisions": len(held_teacher)},
        "dagger": {**asdict(dc), "rounds_detail": rounds_info, "total_decisions": len(samples)},
        "schedule": asdict(tc),
        "reward_scale": scale,
        "training_time_s": round(train_time, 1),
        "times_s": {k: round(v, 1) for k, v in times.items()},
        "losses": losses,
        "heldout": evaluation,
        "versions": {"python": platform.python_version(), "torch": str(torch.__version__), "numpy": np.__version__},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    _atomic_save(model, {**base_meta, "card": card}, out)
    atomic_write_json(out.with_suffix(".card.json"), card)
    atomic_write_text(out.with_suffix(".card.md"), card_markdown(card, out.name))
    return card


def _row(name: str, m: dict | None) -> str:
    if not m:
        return f"| {name} | – | – | – | – |"
    cr = m["critical_recall"]
    recall = "–" if math.isnan(cr) else f"{cr:.3f}"
    return (f"| {name} | {m['decisions']} | {m['top1_label_rate']:.3f} | {m['mean_regret']:.3f} | "
            f"{recall} ({m['critical_decisions']}) |")


def _decay(s: dict) -> str:
    d = s.get("lr_decay", 1.0)
    return "" if d == 1.0 else f" annealed (cosine) to {s['lr'] * d:g} within every fit"


def _stake(card: dict) -> str:
    w = card["schedule"].get("stake_weight", 0.0)
    if not w:
        return ""
    return (f", every decision by 1 + {w:g} × (r_max − r_nearest) / {card['reward_scale']:.3g} (the median reward "
            f"span of the teacher decisions)")


def card_markdown(card: dict, name: str) -> str:
    d, s, g = card["dataset"], card["schedule"], card["dagger"]
    lines = [
        f"# Model card: {name}",
        "",
        f"The `gnn` policy: {s['layers']} message-passing layers (hidden {s['hidden']}, mean + max aggregation,",
        "edge inputs, graph context), frontier readout, listwise loss (softmax over one decision's frontiers",
        f"against q ∝ exp(normalised EM reward / {s['tau']})), trained with DAgger on EM labels.",
        "",
        f"- Teacher data: {d['maps']} maps of {d['map_size']:g} m, profile `{d['profile']}`, training seed domain, "
        f"root seed {d['seed']}; {d['train_maps']} maps ({d['train_decisions']} decisions) for training, "
        f"{d['heldout_maps']} maps ({d['heldout_decisions']} decisions) held out.",
        (f"- DAgger: {g['rounds']} rounds × {g['maps_per_round']} maps; teacher-control probability "
         + ", ".join(f"{r['beta']:.2f}" for r in g["rounds_detail"])
         + "; decisions per round " + ", ".join(str(r["decisions"]) for r in g["rounds_detail"])
         + " (critical fraction " + ", ".join(f"{r['critical_fraction']:.2f}" for r in g["rounds_detail"])
         + f"); {g['total_decisions']} decisions in the last fit."),
        f"- Schedule: Adam lr {s['lr']}{_decay(s)}, weight decay {s['weight_decay']}, {s['batch_decisions']} "
        f"decisions per batch, {s['epochs']} epochs on the teacher data, then {s['epochs_warm']} epochs on all "
        f"data after each round (warm start); critical decisions weighted {s.get('critical_weight', 1.0):g}"
        f"{_stake(card)}; seed {s['seed']}.",
        f"- Training time (rollouts, EM labels and fits; the teacher dataset not included): "
        f"{card['training_time_s']} s ({', '.join(f'{k} {v}' for k, v in card['times_s'].items())}).",
    ]
    h = card.get("heldout") or {}
    if h:
        lines += [
            "",
            "Held-out maps. Teacher states: the EM teacher's own decisions. Own states: the policy rolled",
            "out alone on the same held-out worlds, every decision labelled by EM. Regret: r_max − r_chosen",
            "(raw EM reward). Critical: EM rejects the nearest frontier (its label is 0); recall: a label-1",
            "frontier was chosen (in brackets the number of critical decisions).",
            "",
            "| chooser, states | decisions | top-1 label rate | mean regret | critical recall |",
            "|---|---|---|---|---|",
            _row("gnn, teacher states", h.get("gnn", {}).get("teacher_states")),
            _row("gnn, own states", h.get("gnn", {}).get("own_states")),
        ]
        gcn = h.get("gcn", {})
        if "teacher_states" in gcn:
            lines += [_row(f"gcn ({gcn['weights']}), teacher states", gcn["teacher_states"]),
                      _row("gcn, own states", gcn["own_states"])]
        for key, label in (("teacher_states", "teacher states"), ("gnn_states", "gnn's states"),
                           ("gcn_states", "gcn's states")):
            if key in h.get("nearest", {}):
                lines.append(_row(f"nearest, {label}", h["nearest"][key]))
        for key, label in (("teacher_states", "teacher states"), ("gnn_states", "gnn's states")):
            if key in h.get("random", {}):
                lines.append(_row(f"random (expected), {label}", h["random"][key]))
        if "skipped" in gcn:
            lines += ["", f"gcn not evaluated: {gcn['skipped']}"]
    v = card["versions"]
    lines += ["", f"Versions: Python {v['python']}, torch {v['torch']}, numpy {v['numpy']}.", ""]
    return "\n".join(lines)
