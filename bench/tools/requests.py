"""The request of ``explore-bench timing`` (issue 23): the one home of its defaults and bounds.

Light (no numpy): the CLI declares the command's options with these defaults; ``bench.tools.timing``
carries the request out (``time_core``). The policies named in ``split`` are checked against the
registry when the request is made (that import loads numpy: make requests after
``bench.tools.timing`` is imported, which pins the threads first).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bench.errors import UsageError
from bench.requests import check
from explore.config import PROFILES

#: ``timing --gcn L1,L2`` and ``--gnn L1,L2``: the options of before, short for ``--decisions gcn=L1,L2``.
SHORTHANDS = ("gcn", "gnn")


@dataclass(frozen=True)
class TimingRequest:
    """Whole 40 m nearest trials (``trials``), the per-step split of one trial per ``split`` pair
    (map side, policy) bucketed by ``bucket`` poses; with ``decisions`` ((learned policy, map sizes)
    pairs, any learned policy of explore.registry) only the decision-time split of those models
    instead, on ``gcn_trials`` trials per size with ``weights`` (default: the shipped ones).
    ``json``: also write the figures there. ``against``: another checkout whose code times the same
    splits, interleaved (the ratios printed), ``pairs`` times per split, the order alternating (the
    other checkout first in odd pairs), with the median ratio over the pairs."""

    profile: str = "paper"
    trials: int = 10
    seed: int = 0
    split: tuple[tuple[float, str], ...] = ((40.0, "nearest"), (100.0, "random"))
    bucket: int = 500
    json: Path | None = None
    decisions: tuple[tuple[str, tuple[float, ...]], ...] = ()
    gcn_trials: int = 2
    weights: Path | None = None
    against: Path | None = None
    pairs: int = 1

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise UsageError(f"unknown profile {self.profile!r}; known: {', '.join(PROFILES)}")
        for option, value, least in (("--trials", self.trials, 1), ("--seed", self.seed, 0),
                                     ("--bucket", self.bucket, 1), ("--gcn-trials", self.gcn_trials, 1),
                                     ("--pairs", self.pairs, 1)):
            check(value >= least, option, f"at least {least}", value)
        from explore.registry import learned_names, policy_names

        known, learned = policy_names(), learned_names()
        for size, policy in self.split:
            check(0 < size < float("inf"), "--split map size", "a positive number", size)
            if policy not in known:
                raise UsageError(f"--split: unknown policy {policy!r}; known: {', '.join(known)}")
        for model, sizes in self.decisions:
            if model not in learned:
                raise UsageError(f"--decisions: {model!r} is not a learned policy; learned: {', '.join(learned)}")
            for size in sizes:
                check(0 < size < float("inf"), f"--decisions {model}", "positive map sizes", size)
        if self.pairs > 1 and self.against is None:
            raise UsageError("--pairs: repeats the --against comparison; give --against DIR too")
        if self.against is not None:
            tool = Path(self.against) / "bench" / "tools" / "timing.py"
            if not tool.is_file():
                raise UsageError(f"--against {self.against}: not a checkout of this project (no {tool})")
        if self.json is not None:
            parent = Path(self.json).resolve().parent
            if not parent.is_dir():
                raise UsageError(f"--json {self.json}: folder {parent} does not exist")


def split_text(split: tuple[tuple[float, str], ...]) -> str:
    """``split`` as the text of ``--split`` (``40:nearest,100:random``)."""
    return ",".join(f"{size:g}:{policy}" for size, policy in split)
