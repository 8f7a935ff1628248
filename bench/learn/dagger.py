"""Train the ``gnn`` policy with DAgger on a teacher dataset, and judge learned policies where they act.

Layout of the work folder (``<out stem>.dagger`` beside the weight file; every file is written to a
temporary name and renamed, so an interrupted ``train`` is resumed by running the same command):

* ``model_0.pt``: fitted on the teacher decisions of the training maps of the dataset;
* ``round_k/`` (k = 1..R): the learner ``model_{k-1}`` rolled out on fresh training maps (TRAIN seed
  domain, map indices k * 100000 + i), the EM teacher acting with probability beta_k; every visited
  decision labelled by EM; with mixed sizes (``DaggerConfig.sizes``) the maps of another size than
  the dataset's are in ``round_k_<L>m/``; ``model_k.pt``: ``model_{k-1}`` fitted further on all
  data so far;
* ``heldout_gnn/``, ``heldout_gcn/``: the final gnn and the shipped gcn rolled out alone (beta 0) on
  the held-out maps of the dataset, every decision labelled by EM: the learner-state test sets;
  ``heldout_gnn_<L>m/``: the final gnn alone on ceil(heldout_fraction * rounds * maps) fresh maps of
  each larger size L of ``DaggerConfig.sizes`` (indices from ``HELDOUT_INDEX``, used by no round).

A rollout folder records what made it (profile, map size, seed, learner weights' digest, beta) and
refuses to be resumed by anything else.
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bench.files import atomic_path, atomic_write_json, read_json
from bench.learn.dataset import DatasetSpec, MapJob, load_dataset, map_path, read_samples, run_maps
from bench.learn.requests import DaggerConfig as DaggerConfig  # re-exported: where it lived before
from bench.learn.training import split_maps, write_weights_and_card
from bench.requests import ExecutorRequest
from bench.worker import set_torch_threads
from explore.config import make_config

ROLLOUT_FORMAT = "explore-bench-dagger-rollout/1"
ROUND_STRIDE = 100_000
HELDOUT_INDEX = 1_000_000_000
"""First map index of the held-out maps of the larger sizes (training domain, beyond every round's)."""
VALIDATION_SEED = 1000
"""Root seed of the validation trials (``explore-bench run --seed 1000``) on which the hyper-parameters
and recipes of the learned policies are chosen (issue 22): no report uses it, and the seed-0 trials
of docs/reproducing.md never choose anything. The model card records it with what was chosen."""

Progress = Callable[[str, int, int, str], None]


def round_folder(work: Path, k: int, size: float, dataset_size: float) -> Path:
    return work / (f"round_{k}" if size == float(dataset_size) else f"round_{k}_{size:g}m")


def digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def learned_scorer(kind: str, cfg, weights: Path):
    """The learned policy ``kind`` (explore.registry) with the given weights, as a DAgger learner
    (its ``score_graph``); it draws nothing from its Generator."""
    from explore.learned import GraphPolicy
    from explore.registry import learned_model

    return GraphPolicy.of(learned_model(kind))(cfg, np.random.default_rng(0), weights)


@dataclass(frozen=True)
class RolloutJob(MapJob):
    """One training map driven by the learner (the EM teacher takes control with probability
    ``beta``), every visited decision labelled by EM: a map job of bench.learn.dataset, so it runs on the
    shared executors."""

    kind: str = "gnn"
    weights: str = ""
    beta: float = 0.0

    def policy(self, cfg, seeds):
        from explore.learned import EMTeacher, GraphPolicy
        from explore.registry import learned_model

        # any learned policy of the registry; its rng is its own stream, like every policy's (it draws nothing)
        pol = GraphPolicy.of(learned_model(self.kind))(cfg, seeds.policy_rng(self.kind), self.weights)
        return EMTeacher(cfg, seeds.policy_rng("dagger"), pol, self.beta)


def rollouts(folder: Path, indices: Sequence[int], meta: dict, kind: str, weights: Path, beta: float,
             executor: ExecutorRequest = ExecutorRequest(workers=1), progress: Progress | None = None,
             stage: str = "rollout") -> list[list]:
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
    summary = run_maps(jobs, len(indices) - len(todo), len(indices), executor, cb)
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
    scorer = learned_scorer("gcn", cfg, weights)
    return lambda g: int(np.argmax(scorer.score_graph(g)))


def _fit_round(model, samples, tc, epochs: int, seed: int, progress: Progress | None, stage: str,
               scale: float, sizes: Sequence[float]) -> list[float]:
    """One fit on ``samples``, each decision weighted by ``explore.gnn.decision_weights`` (``scale``:
    the reward scale S of the teacher decisions, the same in every round; ``sizes``: the map size of
    each decision)."""
    from explore.gnn import decision_weights, fit, graph_inputs, target_distribution

    inputs = [graph_inputs(s.graph, tc.feature_set) for s in samples]
    unit = scale if tc.target_scale in ("fixed", "capped") else None
    targets = [target_distribution(s.rewards, tc.tau, unit, tc.target_scale == "capped") for s in samples]
    weights = decision_weights(samples, tc, scale, sizes)
    regrets = [(np.max(s.rewards) - np.asarray(s.rewards, dtype=float)) / scale for s in samples] \
        if tc.regret_weight > 0 else None
    cb = (lambda e, n, loss: progress(stage, e, n, f"loss {loss:.4f}")) if progress else None
    return fit(model, inputs, targets, tc, epochs, seed, cb, weights, regrets)


def _atomic_save(model, meta: dict, path: Path) -> None:
    from explore.gnn import save_weights

    with atomic_path(path) as tmp:
        save_weights(model, meta, tmp)


def _json_spec(obj):
    return json.loads(json.dumps(obj))


def train_gnn(data: Path, out: Path, tc, dc: DaggerConfig, progress: Progress | None = None,
              gcn_weights: Path | None = None, chosen_on: str = "", request: dict | None = None) -> dict:
    """Round 0 on the dataset's teacher decisions, then ``dc.rounds`` DAgger rounds (each on the map
    sizes of ``dc.round_sizes``); write ``out`` and its card (``.card.json``, ``.card.md``); evaluate on
    the held-out maps (teacher states and learner states) the gnn, the gcn (``gcn_weights``, default the
    shipped weights of the profile, skipped when they do not load) and the nearest frontier.
    ``chosen_on``: what the settings were chosen on (recorded in the card with ``VALIDATION_SEED``);
    ``request``: the command's request, recorded in the card. The rollouts run on ``dc.executor``.
    Returns the card."""
    import torch

    from explore.gcn import shipped_weights as gcn_shipped
    from explore.gnn import (
        LEGACY_FEATURE_SET,
        graph_inputs,
        input_bounds,
        input_ranges,
        load_weights,
        new_model,
        reward_scale,
        save_weights,
        weights_meta,
    )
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
    # critical_weight 1 (unweighted), lr_decay 1 (constant), the legacy input set, per-decision targets,
    # no distance term (or floor), the plain readout, no size balance or regret term and a single map size are
    # left out, so that work folders made before these options resume with them
    train_spec = {k: v for k, v in asdict(tc).items() if not (k in ("critical_weight", "lr_decay") and v == 1.0)
                  and not (k == "feature_set" and v == LEGACY_FEATURE_SET)
                  and not (k == "target_scale" and v == "decision")
                  and not (k in ("distance_term", "compare_readout", "size_balance", "distance_floor",
                                 "regret_weight") and not v)}
    scale = reward_scale(data_samples)
    spec = _json_spec({"dataset": {k: meta[k] for k in ("profile", "map_size", "seed")}, "dataset_maps": len(per_map),
                       "train": train_spec,
                       "dagger": {k: v for k, v in asdict(dc).items()
                                  if k != "executor" and not (k == "sizes" and not v)}})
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
    sample_sizes = [float(meta["map_size"])] * len(samples)
    by_size: dict[float, list] = {float(meta["map_size"]): list(data_samples)}
    model_path = work / "model_0.pt"
    if model_path.exists():
        model, m = load_weights(model_path, cfg)
        losses["0"] = m.get("losses", [])
    else:
        t0 = time.perf_counter()
        model = new_model(tc, [graph_inputs(s.graph, tc.feature_set) for s in samples])
        losses["0"] = _fit_round(model, samples, tc, tc.epochs, tc.seed, progress, "fit 0", scale, sample_sizes)
        times["fit_0_s"] = time.perf_counter() - t0
        _atomic_save(model, {**base_meta, "losses": losses["0"]}, model_path)
    for k in range(1, dc.rounds + 1):
        t0 = time.perf_counter()
        beta = dc.beta_of(k)
        new_s, per_size = [], []
        for size, n_maps in dc.round_sizes(meta["map_size"]):
            idx = [k * ROUND_STRIDE + i for i in range(n_maps)]
            got = [s for m in rollouts(round_folder(work, k, size, meta["map_size"]), idx, {**meta, "map_size": size},
                                       "gnn", model_path, beta, dc.executor, progress, f"rollout {k} ({size:g} m)")
                   for s in m]
            by_size.setdefault(size, []).extend(got)
            new_s += got
            sample_sizes += [float(size)] * len(got)
            per_size.append({"map_size": size, "maps": n_maps, "decisions": len(got)})
        times[f"rollout_{k}_s"] = time.perf_counter() - t0
        samples += new_s
        rounds_info.append({"round": k, "beta": beta, "maps": sum(p["maps"] for p in per_size), "decisions": len(new_s),
                            "sizes": per_size,
                            "critical_fraction": float(np.mean([s.labels[0] == 0 for s in new_s])) if new_s else 0.0})
        model_path = work / f"model_{k}.pt"
        if model_path.exists():
            model, m = load_weights(model_path, cfg)
            losses[str(k)] = m.get("losses", [])
        else:
            t0 = time.perf_counter()
            losses[str(k)] = _fit_round(model, samples, tc, tc.epochs_warm, tc.seed + k, progress, f"fit {k}",
                                         scale, sample_sizes)
            times[f"fit_{k}_s"] = time.perf_counter() - t0
            _atomic_save(model, {**base_meta, "losses": losses[str(k)]}, model_path)
    train_time = time.perf_counter() - t_start
    # evaluation on the held-out maps
    evaluation: dict = {}
    if held_maps:
        t0 = time.perf_counter()
        learner = [s for m in rollouts(work / "heldout_gnn", held_maps, meta, "gnn", model_path, 0.0, dc.executor,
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
            gl = [s for m in rollouts(work / "heldout_gcn", held_maps, meta, "gcn", gw, 0.0, dc.executor, progress,
                                      "held-out gcn") for s in m]
            evaluation["gcn"] = {"weights": gw.name, "weights_sha256": digest(gw),
                                 "teacher_states": decision_measures(held_teacher, gcn_choose),
                                 "own_states": decision_measures(gl, gcn_choose)}
            evaluation["nearest"]["gcn_states"] = decision_measures(gl, lambda g: 0)
        for size, n_maps in dc.round_sizes(meta["map_size"]):
            if size == float(meta["map_size"]):
                continue
            n_held = max(1, math.ceil(dc.heldout_fraction * dc.rounds * n_maps))
            own = [s for m in rollouts(work / f"heldout_gnn_{size:g}m", [HELDOUT_INDEX + i for i in range(n_held)],
                                       {**meta, "map_size": size}, "gnn", model_path, 0.0, dc.executor, progress,
                                       f"held-out gnn ({size:g} m)") for s in m]
            evaluation.setdefault("by_map_size", {})[f"{size:g}"] = {
                "maps": n_held, "gnn_own_states": decision_measures(own, gnn_choose),
                "nearest_gnn_states": decision_measures(own, lambda g: 0)}
        times["evaluation_s"] = time.perf_counter() - t0
    card = {
        "model": "gnn",
        "dataset": {**meta, "folder": data.name, "maps": len(per_map), "train_maps": len(train_maps),
                    "heldout_maps": len(held_maps), "train_decisions": len(data_samples),
                    "heldout_decisions": len(held_teacher)},
        "dagger": {**asdict(dc), "rounds_detail": rounds_info, "total_decisions": len(samples)},
        "schedule": asdict(tc),
        "reward_scale": scale,
        **({"travel_weight": model.travel_weight} if model.distance_term else {}),
        "inputs": {"feature_set": tc.feature_set,
                   "bounds": input_bounds(tc.feature_set),
                   "ranges_by_map_size": {f"{size:g}": input_ranges((graph_inputs(s.graph, tc.feature_set) for s in ss),
                                                                    tc.feature_set)
                                          for size, ss in sorted(by_size.items())}},
        "selection": {"validation_seed": VALIDATION_SEED,
                      "chosen_on": chosen_on or "nothing recorded (the defaults of GnnTrainConfig and DaggerConfig)"},
        "training_time_s": round(train_time, 1),
        "times_s": {k: round(v, 1) for k, v in times.items()},
        "losses": losses,
        "heldout": evaluation,
        "versions": {"python": platform.python_version(), "torch": str(torch.__version__), "numpy": np.__version__},
        **({"request": request} if request is not None else {}),
    }
    write_weights_and_card(out, lambda tmp: save_weights(model, {**base_meta, "card": card}, tmp), card,
                           card_markdown(card, out.name))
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


def _regret(card: dict) -> str:
    lam = card["schedule"].get("regret_weight", 0.0)
    return (f"; plus {lam:g} × the expected regret of the softmax, Σ p_f (r_max − r_f) / {card['reward_scale']:.3g}"
            if lam else "")


def _balance(card: dict) -> str:
    return ("; each map size's decisions weigh the same in all in every fit (size balance)"
            if card["schedule"].get("size_balance") else "")


def _round_maps(g: dict) -> str:
    sizes = g.get("sizes") or ()
    if not sizes:
        return f"{g['maps_per_round']} maps"
    return "(" + " + ".join(f"{m} maps of {L:g} m" for L, m in sizes) + ")"


def _inputs_lines(card: dict) -> list[str]:
    inp, sel = card.get("inputs"), card.get("selection")
    lines = []
    if sel:
        lines.append(f"- Selection: settings chosen on {sel['chosen_on']}; validation trials use root seed "
                     f"{sel['validation_seed']} (never the reported seed-0 trials).")
    if not inp:
        return lines
    bounds, ranges = inp.get("bounds"), inp.get("ranges_by_map_size", {})
    sizes = list(ranges)
    lines += ["", f"Inputs: `{inp['feature_set']}`"
              + (", each bounded by construction (bounds below)" if bounds else "")
              + "; the range met on the training data of each map size (teacher and DAgger decisions):", "",
              "| input | bounds | " + " | ".join(f"{L} m" for L in sizes) + " |",
              "|---|---|" + "---|" * len(sizes)]
    names = list(bounds) if bounds else list(next(iter(ranges.values()), {}))
    for n in names:
        b = f"[{bounds[n][0]:g}, {bounds[n][1]:g}]" if bounds else "–"
        cells = [f"[{ranges[L][n][0]:.3g}, {ranges[L][n][1]:.3g}]" if ranges[L].get(n) else "–" for L in sizes]
        lines.append(f"| {n} | {b} | " + " | ".join(cells) + " |")
    return lines


def _target_text(s: dict, card: dict) -> str:
    mode = s.get("target_scale", "decision")
    if mode == "fixed":
        return (f"q ∝ exp((r − r_max) / ({s['tau']} × {card['reward_scale']:.3g})), raw EM rewards over the median "
                "reward span")
    if mode == "capped":
        return (f"q ∝ exp((r − r_max) / ({s['tau']} × min(r_max − r_min, {card['reward_scale']:.3g}))), raw EM "
                "rewards over the decision's span, capped at the median reward span")
    return f"q ∝ exp(normalised EM reward / {s['tau']})"


def _readout_text(card: dict) -> str:
    w = card.get("travel_weight")
    compare = " (reading each frontier against the nearest)" if card["schedule"].get("compare_readout") else ""
    floor = card["schedule"].get("distance_floor", 0.0)
    at_least = f" (at least {floor:g})" if floor else ""
    return compare + ("" if not w else f" less a learned {w:.3g}{at_least} per 10 m of the frontier's distance")


def card_markdown(card: dict, name: str) -> str:
    d, s, g = card["dataset"], card["schedule"], card["dagger"]
    lines = [
        f"# Model card: {name}",
        "",
        f"The `gnn` policy: {s['layers']} message-passing layers (hidden {s['hidden']}, mean + max aggregation,",
        "edge inputs, graph context), frontier readout" + _readout_text(card) + ", listwise loss (softmax over one "
        "decision's frontiers",
        f"against {_target_text(s, card)}), trained with DAgger on EM labels.",
        "",
        f"- Teacher data: {d['maps']} maps of {d['map_size']:g} m, profile `{d['profile']}`, training seed domain, "
        f"root seed {d['seed']}; {d['train_maps']} maps ({d['train_decisions']} decisions) for training, "
        f"{d['heldout_maps']} maps ({d['heldout_decisions']} decisions) held out.",
        (f"- DAgger: {g['rounds']} rounds × {_round_maps(g)}; teacher-control probability "
         + ", ".join(f"{r['beta']:.2f}" for r in g["rounds_detail"])
         + "; decisions per round " + ", ".join(str(r["decisions"]) for r in g["rounds_detail"])
         + " (critical fraction " + ", ".join(f"{r['critical_fraction']:.2f}" for r in g["rounds_detail"])
         + f"); {g['total_decisions']} decisions in the last fit."),
        f"- Schedule: Adam lr {s['lr']}{_decay(s)}, weight decay {s['weight_decay']}, {s['batch_decisions']} "
        f"decisions per batch, {s['epochs']} epochs on the teacher data, then {s['epochs_warm']} epochs on all "
        f"data after each round (warm start); critical decisions weighted {s.get('critical_weight', 1.0):g}"
        f"{_stake(card)}{_balance(card)}{_regret(card)}; seed {s['seed']}.",
        f"- Training time (rollouts, EM labels and fits; the teacher dataset not included): "
        f"{card['training_time_s']} s ({', '.join(f'{k} {v}' for k, v in card['times_s'].items())}).",
    ]
    lines += _inputs_lines(card)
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
        for L, m in (h.get("by_map_size") or {}).items():
            lines += [_row(f"gnn, own states, {m['maps']} fresh {L} m maps", m["gnn_own_states"]),
                      _row(f"nearest, gnn's states, {L} m", m["nearest_gnn_states"])]
        if "skipped" in gcn:
            lines += ["", f"gcn not evaluated: {gcn['skipped']}"]
    v = card["versions"]
    lines += ["", f"Versions: Python {v['python']}, torch {v['torch']}, numpy {v['numpy']}.", ""]
    return "\n".join(lines)
