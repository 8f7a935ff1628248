"""The options of ``explore-bench run`` as one typed request (issue 23): ``RunOptions`` is the only
home of their defaults, bounds and cross-checks; ``bench.runner.plan_run`` takes it and resolves
what needs the registry and the run folder (policies, plugins, configs, resume and growth).

``bench.trials.RunRequest`` stays the run folder's identity (what the manifest records, what
resume and ``compare`` read); ``RunOptions`` is what one command asks for. This module is light (no
numpy): the CLI declares run's options with its defaults. Lists are parsed by the CLI
(``bench.parse``); here every field holds its value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.errors import UsageError
from bench.parse import MAX_SEED, check_name, parse_list
from bench.requests import ExecutorRequest, check
from explore.config import PROFILES

#: Bounds of a request (the specs are built in memory before anything runs).
MAX_TRIALS = 100_000
MAX_SPECS = 1_000_000
MAX_MAP_SIZE = 1000.0
#: ``--policies all``: every registered policy, plugins included.
ALL_POLICIES = "all"
EM_MODES = ("belief", "oracle")


@dataclass(frozen=True)
class RunOptions:
    """What ``explore-bench run`` asks for. ``policies`` None: the paper's policies that can be built
    here (``bench.runner.PAPER_POLICIES``); ``(ALL_POLICIES,)``: every registered one. ``sets``
    (``--set``, ``{section: {field: value}}``) override ``config_file`` (TOML sections), which
    overrides the profile; ``policy_args`` (``--policy-arg``, ``{policy: {key: value}}``) go to the
    factory of the policy; ``policy_aliases`` (``--policy-alias``, ``{alias: policy}``) add a name
    built by another policy's factory. ``em_mode`` None: the profile's."""

    trials: int = 2
    policies: tuple[str, ...] | None = None
    map_sizes: tuple[float, ...] = (40.0,)
    profile: str = "paper"
    seed: int = 0
    out: Path = Path("recordings")
    name: str | None = None
    executor: ExecutorRequest = field(default_factory=lambda: ExecutorRequest("local"))
    record: bool = True
    em_mode: str | None = None
    weights: Path | None = None
    policy_args: dict[str, dict[str, Any]] = field(default_factory=dict)
    policy_aliases: dict[str, str] = field(default_factory=dict)
    sets: dict[str, dict[str, Any]] = field(default_factory=dict)
    config_file: Path | None = None
    trial_timeout: float = 1800.0
    """The time limit of one trial, wall seconds (``--trial-timeout``; 0: none). 30 minutes: the
    longest paper-profile trial measured on the project's 2-core machine is random at 100 m, 149 s
    (docs/reproducing.md), and the largest ``--workers`` allowed (4 per core) makes a trial up to
    about 4 times slower: 1800 s leaves 3 times that margin, yet stops a stuck trial well within a
    long run. (Measured again at load 5-9 on the 2 cores: random's 100 m trial 0, which runs to
    the 5000-step cap, took 328 s with its recording.)"""
    allow_code_change: bool = False
    live: bool = False
    """``--live``: stream every running trial to a Rerun viewer (bench/live.py). Not with Ray: its
    workers may run on other machines, which cannot reach the viewer bound to this one's loopback."""

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise UsageError(f"unknown profile {self.profile!r}; known: {', '.join(PROFILES)}")
        check(isinstance(self.trials, int) and 1 <= self.trials <= MAX_TRIALS, "--trials", f"in [1, {MAX_TRIALS}]",
              self.trials)
        if self.policies is not None and (not self.policies or not all(p.strip() for p in self.policies)):
            raise UsageError(f"--policies must be a list without empty items, got {','.join(self.policies)!r}")
        if not self.map_sizes:
            raise UsageError("--map-sizes must name at least one map size")
        for size in self.map_sizes:
            if not (math.isfinite(size) and size > 0):
                raise UsageError(f"--map-sizes must be positive, got {size:g}")
            if size > MAX_MAP_SIZE:
                raise UsageError(f"--map-sizes must be at most {MAX_MAP_SIZE:g} m, got {size:g}")
        check(isinstance(self.seed, int) and 0 <= self.seed < MAX_SEED, "--seed", f"in [0, {MAX_SEED - 1}]",
              self.seed)
        if not (math.isfinite(self.trial_timeout) and self.trial_timeout >= 0):
            raise UsageError("--trial-timeout must be 0 (no limit) or a positive number of seconds, got "
                             f"{self.trial_timeout}")
        if self.em_mode is not None and self.em_mode not in EM_MODES:
            raise UsageError(f"--em-mode must be belief or oracle, got {self.em_mode!r}")
        if self.name is not None:
            check_name(self.name)
        if self.live and self.executor.executor == "ray":
            raise UsageError("--live streams to a viewer on this machine's loopback, which Ray's workers on other "
                             "machines cannot reach: use --executor local or serial with --live")

    @property
    def every_policy(self) -> bool:
        """The default set (the paper's) or ``all``: a policy that cannot run here is skipped."""
        return self.policies is None or self.policies == (ALL_POLICIES,)


def parse_policies(text: str | None) -> tuple[str, ...] | None:
    """``--policies``: None (the default), ``("all",)``, or the names of a comma-separated list."""
    if text is None:
        return None
    if text.strip() == ALL_POLICIES:
        return (ALL_POLICIES,)
    return tuple(parse_list(text, "--policies"))


def parse_map_sizes(text: str) -> tuple[float, ...]:
    """``--map-sizes``: a comma-separated list of numbers (their bounds are the request's)."""
    sizes = []
    for item in parse_list(text, "--map-sizes"):
        try:
            sizes.append(float(item))
        except ValueError:
            raise UsageError(f"--map-sizes must be numbers, got {item!r}") from None
    return tuple(sizes)
