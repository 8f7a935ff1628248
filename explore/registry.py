"""Policy names -> factories: the built-ins and whatever a plugin registers.

A factory is called as ``factory(cfg, rng, **kwargs)`` and returns an object that follows
``explore.policies.Policy``. EM and the GCN are imported only when built (torch is heavy).

Names are lowercase letters, digits, ``-`` and ``_`` (they name folders and table rows), and a
name is registered once: replacing one (a built-in included) needs ``replace=True``. Each name
keeps where it came from (``policy_source``): "built-in", or what the plugin loader says (the
distribution, its version and the module: ``bench.worker.load_plugins`` reads the
``explore_bench.policies`` entry points).
"""

from __future__ import annotations

import re
from collections.abc import Callable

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


_BUILT_IN = frozenset(_REGISTRY)
_SOURCES: dict[str, dict[str, str]] = {}
NAME_RULE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,39}$")


def check_name(name: str) -> None:
    """ValueError unless ``name`` is 1-40 lowercase letters, digits, '-' or '_' (starting with a
    letter or digit)."""
    if not isinstance(name, str) or not NAME_RULE.match(name):
        raise ValueError(f"policy name {name!r} must be 1-40 lowercase letters, digits, '-' or '_'")


def register(name: str, factory: PolicyFactory, *, replace: bool = False,
             source: dict[str, str] | None = None) -> None:
    """Add a policy (e.g. a user's own) under ``name``; ``unregister`` removes it again. A name that
    exists is refused (ValueError) unless ``replace``; ``source`` says where it comes from."""
    check_name(name)
    if not callable(factory):
        raise ValueError(f"the factory of policy {name!r} is not callable: {factory!r}")
    if name in _REGISTRY and not replace:
        raise ValueError(f"policy {name!r} is already registered ({describe_source(name)}); pass replace=True "
                         "to replace it")
    _REGISTRY[name] = factory
    _SOURCES[name] = dict(source) if source else {"kind": "plugin", "module": getattr(factory, "__module__", "?")}


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)
    _SOURCES.pop(name, None)


def policy_source(name: str) -> dict[str, str]:
    """Where a registered policy comes from: {"kind": "built-in"} or the plugin's description."""
    if name in _SOURCES:
        return dict(_SOURCES[name])
    if name in _BUILT_IN:
        return {"kind": "built-in"}
    if name in _REGISTRY:  # put into the registry by other means than register()
        return {"kind": "plugin", "module": getattr(_REGISTRY[name], "__module__", "?")}
    raise KeyError(name)


def describe_source(name: str) -> str:
    s = policy_source(name)
    if s.get("kind") == "built-in":
        return "built-in"
    dist = f"{s['distribution']} {s.get('version', '')}".strip() if s.get("distribution") else "no distribution"
    return f"plugin {s.get('module', '?')} ({dist})"


def policy_names() -> list[str]:
    return list(_REGISTRY)


def make_policy(name: str, cfg: Config, rng: np.random.Generator, **kwargs) -> Policy:
    if name not in _REGISTRY:
        raise ValueError(f"unknown policy {name!r}; known: {', '.join(_REGISTRY)}")
    return _REGISTRY[name](cfg, rng, **kwargs)
