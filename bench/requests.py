"""Requests shared by several commands (issue 23): the executor choice, and the helpers with which
a command's request is the one home of its options' defaults and bounds.

A request is a frozen dataclass; its ``__post_init__`` refuses an impossible value with a
``UsageError`` of one line naming the option. The CLI declares its options with the request's field
defaults (``field_default``) and hands the parsed values over; it never restates a default or a
bound. This module is light (no numpy, no SLAM stack): the CLI imports it to declare its options.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import MISSING, dataclass, fields
from typing import Any, TypeVar

from bench.errors import UsageError
from bench.executors import EXECUTORS, RAY_MISSING, available_cores, check_address, make_executor, ray_available

#: The cap of ``--workers`` for the local executors: at most this many worker processes per core.
MAX_WORKERS_PER_CORE = 4

T = TypeVar("T")


def field_default(cls: type, name: str) -> Any:
    """The default of dataclass ``cls``'s field ``name`` (also of a ``default_factory``)."""
    for f in fields(cls):
        if f.name == name:
            if f.default is not MISSING:
                return f.default
            if f.default_factory is not MISSING:
                return f.default_factory()
            raise KeyError(f"{cls.__name__}.{name} has no default")
    raise KeyError(f"{cls.__name__} has no field {name!r}")


def build(cls: Callable[..., T], **values: Any) -> T:
    """``cls(**values)`` with a ValueError of its checks (the science core's configs raise those, as
    they cannot import bench) turned into a UsageError; a value of None is left to the default."""
    try:
        return cls(**{k: v for k, v in values.items() if v is not None})
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def check(ok: bool, option: str, what: str, value: Any) -> None:
    """Refuse ``value`` of ``option`` unless ``ok``: "``option`` must be ``what``, got ``value``"."""
    if not ok:
        shown = f"{value:g}" if isinstance(value, float) else str(value)
        raise UsageError(f"{option} must be {what}, got {shown}")


@dataclass(frozen=True)
class ExecutorRequest:
    """Where the jobs of a command run (``--executor``, ``--workers``, ``--address``), checked once.

    ``executor`` None: serial for one worker, else the local process pool. ``workers`` None: every
    core here (with Ray: every CPU of the cluster). ``address``: the Ray cluster (``auto`` or
    HOST:PORT), only with ``executor="ray"``."""

    executor: str | None = None
    workers: int | None = None
    address: str | None = None

    def __post_init__(self) -> None:
        if self.executor is not None and self.executor not in EXECUTORS:
            raise UsageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {self.executor!r}")
        if self.workers is not None:
            check(isinstance(self.workers, int) and self.workers >= 1, "--workers", "at least 1", self.workers)
            cap = MAX_WORKERS_PER_CORE * available_cores()
            if self.executor != "ray" and self.workers > cap:
                raise UsageError(f"--workers {self.workers} is more than {MAX_WORKERS_PER_CORE} per core "
                                 f"({available_cores()} cores here, at most {cap})")
        if self.address is not None and self.executor != "ray":
            raise UsageError(f"--address is for --executor ray, not {self.executor or 'the default'}")
        if self.executor == "ray":
            if not ray_available():
                raise UsageError(RAY_MISSING)
            if self.address is not None:
                try:
                    check_address(self.address)
                except ValueError as exc:
                    raise UsageError(str(exc)) from None

    @property
    def n_workers(self) -> int | None:
        """Worker processes (None: every CPU of the Ray cluster)."""
        if self.workers is not None:
            return self.workers
        return None if self.executor == "ray" else available_cores()

    @property
    def name(self) -> str:
        """The executor that runs: ``executor``, else serial for one worker and local for more."""
        return self.executor or ("serial" if (self.n_workers or 1) <= 1 else "local")

    def make(self) -> Any:
        """A new executor of bench.executors for this request (closed by the caller)."""
        return make_executor(self.name, self.n_workers, self.address)


def as_json(request: Any) -> dict:
    """A request as JSON values (``dataclasses.asdict``; paths as text, tuples as lists): how a
    command records the request it ran."""
    import json
    from dataclasses import asdict

    return json.loads(json.dumps(asdict(request), default=str))
