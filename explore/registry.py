"""Policy names -> factories: the built-ins and whatever a plugin registers.

A factory is called as ``factory(cfg, rng, **kwargs)`` and returns an object that follows
``explore.policies.Policy``. EM and the GCN are imported only when built (torch is heavy).

Names are lowercase letters, digits, ``-`` and ``_`` (they name folders and table rows), and a
name is registered once: replacing one (a built-in included) needs ``replace=True``. Each name
keeps where it came from (``policy_source``): "built-in", or what the plugin loader says (the
distribution, its version and the module: ``bench.worker.load_plugins`` reads the
``explore_bench.policies`` entry points).

A learned policy (one that takes weights) is registered with ``register_learned``: its entry
(``Learned``) names the model's kit (``explore.learned.LearnedModel``: how its weights load and
score) and the trainer that makes them (an object of ``bench.learn.train.Trainer``, named by
"module:attribute" so that explore never imports bench). The runner's list of policies that take
``--weights`` (``learned_names``), ``train --model``'s choices (``trainer_names``) and
``explore-bench timing``'s decision splits are read from these entries.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from explore.config import Config
from explore.policies import NearestFrontier, Policy, RandomFrontier

if TYPE_CHECKING:
    from explore.learned import LearnedModel

PolicyFactory = Callable[..., Policy]


@dataclass(frozen=True)
class Learned:
    """A learned policy's entry: its kit (a ``LearnedModel`` or "module:attribute" of one, imported
    when first needed: torch) and the trainer that makes its weights (a ``bench.learn.train.Trainer``
    or "module:attribute" of one; None: ``train`` cannot make them)."""

    kit: Any
    trainer: Any = None


def resolve(ref: Any) -> Any:
    """The object a "module:attribute" reference names (anything else: itself)."""
    if not isinstance(ref, str):
        return ref
    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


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


_LEARNED: dict[str, Learned] = {"gcn": Learned("explore.gcn:KIT", "bench.learn.train:GCN_TRAINER"),
                                 "gnn": Learned("explore.gnn:KIT", "bench.learn.train:GNN_TRAINER")}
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
    _LEARNED.pop(name, None)  # register_learned adds the entry again
    _SOURCES[name] = dict(source) if source else {"kind": "plugin", "module": getattr(factory, "__module__", "?")}


def register_learned(name: str, kit: Any, trainer: Any = None, *, replace: bool = False,
                     source: dict[str, str] | None = None) -> None:
    """Register a learned policy: ``kit`` (a ``LearnedModel`` or "module:attribute") built as a
    ``explore.learned.GraphPolicy`` (arguments: ``weights``), ``trainer`` what ``train --model NAME``
    runs. The one registration a new learned model needs besides its own module."""

    def factory(cfg: Config, rng: np.random.Generator, **kwargs: Any) -> Policy:
        from explore.learned import GraphPolicy

        return GraphPolicy.of(resolve(kit))(cfg, rng, **kwargs)

    factory.__module__ = kit.split(":")[0] if isinstance(kit, str) else getattr(kit.load, "__module__", "?")
    register(name, factory, replace=replace, source=source)
    _LEARNED[name] = Learned(kit, trainer)


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)
    _SOURCES.pop(name, None)
    _LEARNED.pop(name, None)


def learned_names() -> list[str]:
    """The registered policies that take weights (``run --weights``), in registration order."""
    return [n for n in _REGISTRY if n in _LEARNED]


def learned_model(name: str) -> LearnedModel:
    """The kit of learned policy ``name`` (ValueError when it is none)."""
    if name not in _LEARNED or name not in _REGISTRY:
        raise ValueError(f"policy {name!r} is not a learned policy; learned: {', '.join(learned_names())}")
    return resolve(_LEARNED[name].kit)


def trainer_names() -> list[str]:
    """The learned policies whose weights ``train --model`` makes."""
    return [n for n in learned_names() if _LEARNED[n].trainer is not None]


def trainer(name: str) -> Any:
    """The trainer of learned policy ``name`` (ValueError when ``train`` cannot make its weights)."""
    if name not in trainer_names():
        raise ValueError(f"no trainer for model {name!r}; known: {', '.join(trainer_names())}")
    return resolve(_LEARNED[name].trainer)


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
