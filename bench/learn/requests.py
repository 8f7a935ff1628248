"""The requests of the learn station (issue 23): ``dataset`` and ``train`` as typed, frozen values.

Each request is the one home of its command's defaults, bounds and cross-checks: ``__post_init__``
refuses an impossible value with a ``UsageError`` naming the option, before anything is written.
They are serialisable (``dataclasses.asdict``) and recorded where the command writes (the dataset
folder's ``request.json``, the model card's ``request``). Light (no numpy, no torch): the CLI
declares its options with these defaults. Checking a ``TrainRequest``'s model reads the policy
registry (``explore.registry``, numpy): ``train --model`` takes every learned policy with a trainer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from bench.errors import UsageError
from bench.requests import ExecutorRequest, check
from explore.config import PROFILES, make_config
from explore.training_config import GnnTrainConfig, TrainConfig

FORMAT = "explore-bench-dataset/1"
#: At most this many training maps in one dataset.
MAX_MAPS = 1_000_000
#: The fields of ``TrainRequest`` that hold a trainer's settings (``bench.learn.train.Trainer.schedule``).
SCHEDULES = ("gcn", "gnn")
HELDOUT_FRACTION = 0.1
"""Fraction of a dataset's maps held out for evaluation (the last ceil(f * maps))."""


def _check_heldout(value: float, option: str = "--heldout") -> None:
    check(math.isfinite(value) and 0 <= value < 1, option, "in [0, 1)", value)


@dataclass(frozen=True)
class DatasetSpec:
    """What a dataset's maps are: the identity of a dataset folder (``dataset.json``)."""

    profile: str = "paper"
    map_size: float = 40.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise UsageError(f"--profile must be one of {', '.join(PROFILES)}, got {self.profile!r}")
        check(0 <= self.seed < 2**63, "--seed", "in [0, 2^63)", self.seed)
        try:
            make_config(self.profile, self.map_size)
        except ValueError as exc:
            raise UsageError(f"invalid configuration: {exc}") from None

    def to_json(self) -> dict:
        return {"format": FORMAT, "profile": self.profile, "map_size": self.map_size, "seed": self.seed}


@dataclass(frozen=True)
class DatasetRequest:
    """``explore-bench dataset``: run the EM teacher on maps 0..maps-1 of ``spec`` into ``out``."""

    out: Path = Path("recordings/datasets/paper40")
    maps: int = 500
    spec: DatasetSpec = DatasetSpec()
    executor: ExecutorRequest = ExecutorRequest()

    def __post_init__(self) -> None:
        check(1 <= self.maps <= MAX_MAPS, "--maps", f"in [1, {MAX_MAPS}]", self.maps)


@dataclass(frozen=True)
class DaggerConfig:
    rounds: int = 3
    maps_per_round: int = 100
    beta: float = 0.5
    """Teacher-control probability of round 1, falling linearly to 0 in the last round."""
    heldout_fraction: float = HELDOUT_FRACTION
    executor: ExecutorRequest = ExecutorRequest(workers=1)
    """Where the rollouts run (``--executor``, ``--workers``, ``--address``); not part of a work
    folder's identity."""
    sizes: tuple[tuple[float, int], ...] = ()
    """Mixed-size DAgger (issue 22): (map side in metres, maps per round) for every size rolled out in
    each round, e.g. ((40, 100), (60, 30), (100, 15)); empty: ``maps_per_round`` maps of the dataset's
    size (the recipe of the weights shipped before). EM labels cost about 60 ms per decision at 100 m
    (about 15 s per map), against 0.7 s per map at 40 m, so the large sizes get fewer maps."""

    def __post_init__(self) -> None:
        check(self.rounds >= 0, "--dagger-rounds", ">= 0", self.rounds)
        check(self.maps_per_round >= 1, "--dagger-maps", ">= 1", self.maps_per_round)
        check(math.isfinite(self.beta) and 0 <= self.beta <= 1, "--beta", "in [0, 1]", self.beta)
        _check_heldout(self.heldout_fraction)
        seen: list[float] = []
        for size, maps in self.sizes:
            if not (math.isfinite(size) and size > 0) or maps < 1:
                raise UsageError(f"--dagger-sizes: sizes must be > 0 metres and maps >= 1, got {size:g}:{maps}")
            if size in seen:
                raise UsageError(f"--dagger-sizes names {size:g} m twice")
            seen.append(size)

    def beta_of(self, k: int) -> float:
        if self.rounds <= 1:
            return 0.0 if self.rounds == 1 else self.beta
        return self.beta * (self.rounds - k) / (self.rounds - 1)

    def round_sizes(self, dataset_size: float) -> list[tuple[float, int]]:
        """(map side, maps) rolled out in every round."""
        return [(float(L), int(m)) for L, m in self.sizes] or [(float(dataset_size), self.maps_per_round)]


@dataclass(frozen=True)
class TrainRequest:
    """``explore-bench train``: fit ``model`` (a learned policy with a trainer in explore.registry) on
    the dataset folder ``data``; write ``weights`` (default recordings/<model>/<model>.pt) and its card.
    ``gcn`` is the schedule of the paper's GCN (and of any trainer whose ``schedule`` is "gcn"); ``gnn``
    and ``dagger`` those of the gnn (its teacher fit, then DAgger rounds); ``heldout_fraction`` of the gcn
    (the gnn's is ``dagger.heldout_fraction``). ``chosen_on``: what the gnn's settings were chosen on."""

    data: Path
    model: str = "gcn"
    weights: Path | None = None
    gcn: TrainConfig = TrainConfig()
    gnn: GnnTrainConfig = GnnTrainConfig()
    dagger: DaggerConfig = DaggerConfig()
    heldout_fraction: float = HELDOUT_FRACTION
    chosen_on: str = ""

    def __post_init__(self) -> None:
        _check_model(self.model)
        _check_heldout(self.heldout_fraction)
        if self.out.exists() and self.out.is_dir():
            raise UsageError(f"--weights {self.out} is a folder; give a file name")
        if not (Path(self.data) / "dataset.json").is_file():
            raise UsageError(f"{self.data} is not a dataset folder (no dataset.json)")

    @property
    def out(self) -> Path:
        """The weight file written."""
        return self.weights if self.weights is not None else Path(f"recordings/{self.model}/{self.model}.pt")

    @property
    def work(self) -> Path | None:
        """The gnn's resumable work folder beside the weights (None for the gcn)."""
        from explore.registry import trainer

        return self.out.parent / f"{self.out.stem}.dagger" if trainer(self.model).resumes else None


def models() -> list[str]:
    """The learned models ``train`` makes: those with a trainer in explore.registry (a plugin's too,
    once ``bench.worker.load_plugins`` ran)."""
    from explore.registry import trainer_names

    return trainer_names()


def _check_model(model: str) -> None:
    known = models()
    if model not in known:
        raise UsageError(f"--model must be {' or '.join(known)}, got {model!r}")


#: Options of ``train`` that both models take, each setting a field of the model's config:
#: option name -> (TrainConfig field, GnnTrainConfig field).
SHARED_TRAIN_OPTIONS = {"batch_graphs": ("batch_graphs", "batch_decisions"), "epochs": ("epochs_per_round", "epochs"),
                        "lr": ("lr", "lr"), "hidden": ("hidden", "hidden"), "seed": ("seed", "seed")}


def train_request(data: Path, model: str, weights: Path | None, shared: dict, gcn: dict, gnn: dict, dagger: dict,
                  heldout: float | None = None, chosen_on: str = "") -> TrainRequest:
    """The request of the given options (None: not given, the model's default): ``shared`` are those
    of ``SHARED_TRAIN_OPTIONS`` (set on the model's config), ``gcn``, ``gnn``, ``dagger`` fields of
    those configs; ``heldout`` is the gcn's ``heldout_fraction`` or the gnn's DAgger one."""
    from bench.requests import build
    from explore.registry import trainer

    _check_model(model)
    schedule = trainer(model).schedule
    side = SCHEDULES.index(schedule)
    picked = {fields[side]: shared.get(name) for name, fields in SHARED_TRAIN_OPTIONS.items()}
    if schedule == "gcn":
        return build(TrainRequest, data=data, model=model, weights=weights, gcn=build(TrainConfig, **gcn, **picked),
                     heldout_fraction=heldout, chosen_on=chosen_on)
    return build(TrainRequest, data=data, model=model, weights=weights, gnn=build(GnnTrainConfig, **gnn, **picked),
                 dagger=build(DaggerConfig, **dagger, heldout_fraction=heldout), chosen_on=chosen_on)


__all__ = ["FORMAT", "MAX_MAPS", "SCHEDULES", "models", "HELDOUT_FRACTION", "DatasetSpec", "DatasetRequest",
           "DaggerConfig", "TrainRequest", "SHARED_TRAIN_OPTIONS", "train_request"]
