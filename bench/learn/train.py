"""``explore-bench train`` as a library call: ``train(request, progress) -> TrainResult``.

The request (``bench.learn.requests.TrainRequest``) is checked when it is made; here it is carried
out: the trainer of its model (the paper's GCN: ``bench.learn.training``; the gnn with DAgger:
``bench.learn.dagger``; a plugin's: its registry entry names its ``Trainer``), SIGINT, SIGTERM and
SIGHUP turned into one line and exit 128 + the signal (``bench.worker.stop_signals``, as in
``run``), a full disk into ``DiskFull`` (exit 1), any other write error into one line. The model
card records the request (``request``, by ``card_request``: no path of the training machine).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

from bench.errors import BenchError, DiskFull, UsageError, is_disk_full
from bench.learn.requests import TrainRequest
from bench.requests import as_json
from bench.worker import stop_signals

#: ``progress(stage, done, total, info)``: the stage ("training", "fit 0", "rollout 1 (40 m)", ...),
#: its steps done and in all, and a short text (the loss).
Progress = Callable[[str, int, int, str], None]


@dataclass(frozen=True)
class Trainer:
    """What ``train --model NAME`` runs for a learned model (named by its entry in explore.registry,
    ``register_learned``): ``fit(request, progress) -> card`` writes the weights and their card;
    ``schedule`` the field of ``TrainRequest`` that holds its settings ("gcn": a ``TrainConfig``,
    "gnn": a ``GnnTrainConfig`` with ``dagger``); ``resumes``: it keeps its finished steps in the work
    folder ``<weights stem>.dagger`` and a second run resumes them; ``lines(card, weights, work)``: what
    the command prints."""

    fit: Callable[[TrainRequest, Progress | None], dict]
    schedule: str = "gcn"
    resumes: bool = False
    lines: Callable[[dict, Path, Path | None], list[str]] = lambda card, out, work: [f"weights: {out}"]


@dataclass(frozen=True)
class TrainResult:
    request: TrainRequest
    weights: Path
    card: dict
    work: Path | None = None
    """The work folder of a trainer that resumes (the gnn's); None for the others."""

    def lines(self) -> list[str]:
        """What the command prints: the held-out measures and where the files are."""
        from explore.registry import trainer

        return list(trainer(self.request.model).lines(self.card, self.weights, self.work))


def _gcn_lines(card: dict, out: Path, work: Path | None) -> list[str]:
    h = card["heldout_top1_label_rate"]
    head = ([f"held-out decisions {h['decisions']}: top-1 has label 1 for GCN {h['gcn']:.3f}, "
             f"random {h['random']:.3f}, nearest {h['nearest']:.3f}"] if h else [])
    return [*head, f"weights: {out} (card {out.with_suffix('.card.md')}, loss curve {out.with_suffix('.loss.png')})"]


def _gnn_lines(card: dict, out: Path, work: Path | None) -> list[str]:
    lines = []
    g = card["heldout"].get("gnn")
    for key in ("teacher_states", "own_states") if g else ():
        m = g[key]
        lines.append(f"held-out {key.replace('_', ' ')}: {m['decisions']} decisions, top-1 label rate "
                     f"{m['top1_label_rate']:.3f}, mean regret {m['mean_regret']:.3f}, critical recall "
                     f"{m['critical_recall']:.3f}")
    for size, m in (card["heldout"].get("by_map_size") or {}).items():
        o = m["gnn_own_states"]
        lines.append(f"held-out own states, {size} m: {o['decisions']} decisions, top-1 label rate "
                     f"{o['top1_label_rate']:.3f}, mean regret {o['mean_regret']:.3f}, critical recall "
                     f"{o['critical_recall']:.3f}")
    return [*lines, f"weights: {out} (card {out.with_suffix('.card.md')}; work folder {work})"]


def _os_error(exc: OSError, out: Path, kept: str) -> NoReturn:
    if is_disk_full(exc):
        raise DiskFull(f"no space left on the device of {out.parent}; {kept}; free space and run the same "
                       "command again") from None
    raise BenchError(f"cannot write {out}: {exc.strerror or exc}", 1) from None


def train(request: TrainRequest, progress: Progress | None = None) -> TrainResult:
    """Train the request's model (its trainer: explore.registry); write its weights and card (which
    records the request)."""
    # the trainers and what they load (torch, numba, the SLAM stack) first, before the stop handler:
    # a signal landing inside an import could be swallowed by a library's `except Exception`
    import bench.learn.dagger
    import bench.learn.training  # noqa: F401
    import explore.gnn  # noqa: F401
    from explore.registry import learned_model, trainer
    from explore.weights import WeightsError

    chosen: Trainer = trainer(request.model)
    learned_model(request.model)  # its module too (a third model's torch code)
    out, work = request.out, request.work
    if chosen.resumes:
        stopped = f"interrupted; run the same command again to resume from {work}"
        kept = f"finished rounds are kept in {work}"
    else:
        stopped = (f"interrupted; nothing written to {out} ({request.model} training does not resume: run the "
                   "command again to start over)")
        kept = "nothing was written over the weights or their card"
    with stop_signals(lambda sig: f"{stopped} (interrupted by {sig})"):
        try:
            card = chosen.fit(request, progress)
        except (ValueError, WeightsError) as exc:
            raise UsageError(str(exc)) from None
        except OSError as exc:
            _os_error(exc, out, kept)
    return TrainResult(request, out, card, work)


def portable_path(path: Path | str) -> str:
    """A path as a shipped file records it: as given where it was relative (to the folder the command
    ran in, the project's root in every documented command), relative to the current folder where an
    absolute path lies under it, else its last part alone (as ``dataset.folder`` names the dataset),
    since a path of the training machine means nothing on another."""
    p = Path(path)
    if not p.is_absolute():
        return p.as_posix()
    try:
        return p.relative_to(Path.cwd()).as_posix()
    except ValueError:
        return p.name


def card_request(request: TrainRequest) -> dict:
    """The request as a model card records it: ``as_json``, with the dataset folder and the weight file
    by ``portable_path``."""
    out = as_json(request)
    for key in ("data", "weights"):
        if out.get(key) is not None:
            out[key] = portable_path(out[key])
    return out


def _train_gcn(request: TrainRequest, progress: Progress | None) -> dict:
    from bench.learn.training import train_from_dataset

    tc = request.gcn

    def steps(step: int, total: int, loss: float) -> None:
        if progress is not None and (step % 25 == 0 or step == total):
            progress("training", step, total, f"loss {loss:.4f}")

    if progress is not None:
        progress("training", 0, tc.rounds * tc.epochs_per_round, "")
    return train_from_dataset(request.data, request.out, tc, request.heldout_fraction, steps,
                              request=card_request(request))


def _train_gnn(request: TrainRequest, progress: Progress | None) -> dict:
    from bench.learn.dagger import train_gnn

    return train_gnn(request.data, request.out, request.gnn, request.dagger, progress, chosen_on=request.chosen_on,
                     request=card_request(request))


#: The trainers of the built-in learned models (their registry entries name them).
GCN_TRAINER = Trainer(_train_gcn, "gcn", False, _gcn_lines)
GNN_TRAINER = Trainer(_train_gnn, "gnn", True, _gnn_lines)
