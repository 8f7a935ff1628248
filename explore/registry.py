"""Policy names -> factories: the built-ins and whatever a plugin registers.

A factory is called as ``factory(cfg, rng, **kwargs)`` and returns an object that follows
``explore.policies.Policy``. EM and the GCN are imported only when built (torch is heavy).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from explore.config import Config
from explore.policies import NearestFrontier, Policy, RandomFrontier

PolicyFactory = Callable[..., Policy]


def _em(cfg: Config, rng: np.random.Generator, **kwargs) -> Policy:
    from explore.em import EMPolicy

    return EMPolicy(cfg, rng, **kwargs)


def _gcn(cfg: Config, rng: np.random.Generator, **kwargs) -> Policy:
    from explore.gcn import GCNPolicy  # torch is imported only when the GCN is used

    return GCNPolicy(cfg, rng, **kwargs)


def _gnn(cfg: Config, rng: np.random.Generator, **kwargs) -> Policy:
    from explore.gnn import GNNPolicy  # message passing + DAgger (issue 12); torch only when used

    return GNNPolicy(cfg, rng, **kwargs)


_REGISTRY: dict[str, PolicyFactory] = {"nearest": NearestFrontier, "random": RandomFrontier, "em": _em, "gcn": _gcn,
                                       "gnn": _gnn}


def register(name: str, factory: PolicyFactory) -> None:
    """Add a policy (e.g. a user's own) under ``name``; ``unregister`` removes it again."""
    _REGISTRY[name] = factory


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)


def policy_names() -> list[str]:
    return list(_REGISTRY)


def make_policy(name: str, cfg: Config, rng: np.random.Generator, **kwargs) -> Policy:
    if name not in _REGISTRY:
        raise ValueError(f"unknown policy {name!r}; known: {', '.join(_REGISTRY)}")
    return _REGISTRY[name](cfg, rng, **kwargs)
