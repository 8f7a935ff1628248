"""Train the GCN on a dataset folder; write the weights, a loss curve and a model card."""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from bench.files import fsync_dir, fsync_file, temp_path
from bench.learn.dataset import load_dataset
from bench.worker import set_torch_threads
from explore.config import make_config
from explore.gcn import TrainConfig, evaluate, save_weights, train, weights_meta


def split_maps(n_maps: int, heldout_fraction: float) -> tuple[list[int], list[int]]:
    """The last ceil(f * n) maps are held out (at least one when there are two or more maps)."""
    n_held = int(np.ceil(heldout_fraction * n_maps)) if n_maps > 1 else 0
    n_held = min(max(n_held, 1 if n_maps > 1 else 0), n_maps - 1)
    return list(range(n_maps - n_held)), list(range(n_maps - n_held, n_maps))


def write_weights_and_card(out: Path, write_weights: Callable[[Path], object], card: dict, markdown: str,
                           extra: Sequence[tuple[Path, Callable[[Path], object]]] = ()) -> None:
    """Write the weight file ``out``, its cards (``.card.json``, ``.card.md``) and any ``extra`` files
    (path, writer of a temporary path) so that no weight file is ever left without its card: every
    file goes to a temporary name first (a full disk or a signal stops there, and the temporaries are
    removed), then the cards and extras are renamed into place and the weights last."""
    out.parent.mkdir(parents=True, exist_ok=True)
    json_text = json.dumps(card, indent=2, sort_keys=False) + "\n"
    writers: list[tuple[Path, Callable[[Path], object]]] = [
        *extra,
        (out.with_suffix(".card.json"), lambda t: t.write_text(json_text)),
        (out.with_suffix(".card.md"), lambda t: t.write_text(markdown)),
        (out, write_weights),
    ]
    temps: list[tuple[Path, Path]] = []
    try:
        for path, write in writers:
            tmp = temp_path(path)
            temps.append((tmp, path))
            write(tmp)
            fsync_file(tmp)
        for tmp, path in temps:
            os.replace(tmp, path)
    finally:
        for tmp, _ in temps:
            try:
                tmp.unlink()
            except OSError:
                pass
    fsync_dir(out.parent)


def train_from_dataset(data: Path, out: Path, tc: TrainConfig, heldout_fraction: float = 0.1,
                       progress: Callable[[int, int, float], None] | None = None, request: dict | None = None) -> dict:
    """Train with ``tc`` on the training maps, evaluate on the held-out maps, write ``out`` (weights),
    ``out``.loss.png and ``out``.card.json / .md. ``request``: the command's request, recorded in the
    card. Returns the card."""
    import torch

    set_torch_threads(torch)
    meta, per_map = load_dataset(data)
    cfg = make_config(meta["profile"], meta["map_size"])
    train_maps, held_maps = split_maps(len(per_map), heldout_fraction)
    train_s = [s for i in train_maps for s in per_map[i]]
    held_s = [s for i in held_maps for s in per_map[i]]
    if not train_s:
        raise ValueError(f"{data} has no training decisions")
    t0 = time.perf_counter()
    model, losses = train(train_s, tc, cfg.graph.self_loop_weight, progress)
    train_s_time = time.perf_counter() - t0
    held = evaluate(model, held_s, cfg.graph.self_loop_weight) if held_s else None
    card = {
        "dataset": {**meta, "folder": data.name, "maps": len(per_map), "train_maps": len(train_maps),
                    "heldout_maps": len(held_maps), "train_decisions": len(train_s),
                    "heldout_decisions": len(held_s),
                    "positive_fraction": float(np.mean(np.concatenate([s.labels for s in train_s])))},
        "schedule": asdict(tc),
        "training_time_s": round(train_s_time, 1),
        "final_loss_mean_last_100": float(np.mean(losses[-100:])),
        "heldout_top1_label_rate": asdict(held) if held else None,
        "versions": {"python": platform.python_version(), "torch": str(torch.__version__), "numpy": np.__version__},
        **({"request": request} if request is not None else {}),
    }
    write_weights_and_card(out, lambda tmp: save_weights(model, weights_meta(cfg, tc, {"card": card}), tmp), card,
                           card_markdown(card, out.name),
                           [(out.with_suffix(".loss.png"), lambda tmp: _loss_plot(losses, tc, tmp))])
    return card


def _loss_plot(losses: list[float], tc: TrainConfig, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
    x = np.arange(1, len(losses) + 1)
    ax.plot(x, losses, lw=0.5, alpha=0.4, label="per step")
    k = max(1, tc.epochs_per_round // 10)
    if len(losses) >= k:
        ax.plot(x[k - 1:], np.convolve(losses, np.ones(k) / k, mode="valid"), lw=1.2, label=f"mean of {k}")
    for r in range(1, tc.rounds):
        ax.axvline(r * tc.epochs_per_round, color="0.85", lw=0.5, zorder=0)
    ax.set_xlabel("optimisation step (new batch of graphs at each grey line)")
    ax.set_ylabel("weighted BCE")
    ax.set_yscale("log")
    ax.legend(frameon=False)
    fig.tight_layout()
    try:
        fig.savefig(path, format="png")
    finally:
        plt.close(fig)


def card_markdown(card: dict, name: str) -> str:
    d, s, h = card["dataset"], card["schedule"], card["heldout_top1_label_rate"]
    lines = [
        f"# Model card: {name}",
        "",
        "The paper's GCN (two graph convolutions 5 → 1000 → 1, ReLU, dropout 0.5, sigmoid), trained on",
        "the EM teacher's decisions (labels of Eq. 7: normalised reward > 0.95).",
        "",
        f"- Data: {d['maps']} maps of {d['map_size']:g} m, profile `{d['profile']}`, training seed domain, root "
        f"seed {d['seed']}; {d['train_maps']} maps ({d['train_decisions']} decisions) for training, "
        f"{d['heldout_maps']} maps ({d['heldout_decisions']} decisions) held out. "
        f"Label-1 fraction over training nodes of frontiers: {d['positive_fraction']:.3f}.",
        f"- Schedule: {s['rounds']} rounds × {s['batch_graphs']} graphs × {s['epochs_per_round']} epochs, "
        f"Adam lr {s['lr']}, pos_weight {s['positive_weight']}, loss over {s['loss_nodes']} nodes, seed {s['seed']}.",
        f"- Training time: {card['training_time_s']} s; mean loss over the last 100 steps "
        f"{card['final_loss_mean_last_100']:.4f}.",
    ]
    if h:
        lines += [
            "",
            f"Held-out decisions ({h['decisions']}): how often the top-ranked frontier has label 1.",
            "",
            "| chooser | top-1 has label 1 |",
            "|---|---|",
            f"| GCN (arg-max probability) | {h['gcn']:.3f} |",
            f"| random candidate (expected) | {h['random']:.3f} |",
            f"| nearest frontier (candidate 0) | {h['nearest']:.3f} |",
        ]
    v = card["versions"]
    lines += ["", f"Versions: Python {v['python']}, torch {v['torch']}, numpy {v['numpy']}.", ""]
    return "\n".join(lines)
