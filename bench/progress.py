"""The progress of a run on the terminal, or in a log when there is none.

On a terminal: a bar of trials (done / total, running, failed, elapsed, ETA) and one line per running
trial with the step it is at (workers report their step about once a second). Without one (Slurm,
nohup, CI): one plain line every ``interval_s`` seconds, and one when the run ends. The ETA is the
mean wall time of the trials finished in this session, times those left, over the trials in flight
at once: rough on mixed map sizes, but it moves while a long trial runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from rich.console import Console

#: Without a terminal, ``run`` and ``reproduce`` print a progress line this often (seconds).
PROGRESS_INTERVAL_S = 30.0


def _hms(seconds: float) -> str:
    s = int(max(0.0, seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class RunProgress:
    """``on_plan(total, already)`` and ``on_event(kind, spec, result)`` for ``bench.runner.execute``;
    use as a context manager."""

    def __init__(self, console: Console, interval_s: float = PROGRESS_INTERVAL_S, live: bool | None = None,
                 where: str = "") -> None:
        self.where = where
        self.console = console
        self.live = console.is_terminal if live is None else live
        self.interval_s = interval_s
        self.total = 0
        self.already = 0
        self.done = 0
        self.failed = 0
        self.running: dict[Any, int] = {}  # spec -> last reported step
        self.t0 = time.monotonic()
        self.last_line = self.t0
        self.finished_s: list[float] = []
        self.started_at: dict[Any, float] = {}
        self._progress: Any = None
        self._task: Any = None
        self._rows: dict[Any, Any] = {}
        self.expected = False  # expect(): the total is a whole plan's, over several runs

    # -- context ------------------------------------------------------------------------------------
    def __enter__(self) -> RunProgress:
        if self.live:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(TextColumn("{task.description}"), BarColumn(bar_width=None),
                                      MofNCompleteColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn(),
                                      console=self.console, transient=False, expand=False)
            self._progress.__enter__()
            self._task = self._progress.add_task("[bold]trials", total=None, info="")
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            for row in self._rows.values():
                self._progress.remove_task(row)
            self._rows.clear()
            self._progress.__exit__(*exc)
        elif self.total:
            self._line(final=True)

    # -- the runner's callbacks ---------------------------------------------------------------------------
    def expect(self, total: int) -> None:
        """The trials of a whole plan of several runs, one after the other (``explore-bench
        reproduce``): each run's ``on_plan`` then adds its already-done trials to one display."""
        self.total, self.expected = total, True
        self._refresh()

    def on_plan(self, total: int, already: int) -> None:
        if self.expected:
            self.already += already
        else:
            self.total, self.already = total, already
        if already:
            self.console.print(f"resuming {self.where}: {already} of {total} trials already done".replace(" :", ":"),
                               soft_wrap=True, markup=False, highlight=False)
        self._refresh()

    def on_event(self, kind: str, spec: Any, result: Any) -> None:
        now = time.monotonic()
        if kind == "start":
            self.running[spec] = 0
            self.started_at[spec] = now
            if self._progress is not None:
                self._rows[spec] = self._progress.add_task(f"  {spec.label}", total=None, info="starting")
        elif kind == "done":
            self.running.pop(spec, None)
            self.finished_s.append(now - self.started_at.pop(spec, now))
            self.done += 1
            if result is not None and getattr(result, "status", "done") != "done":
                self.failed += 1
            if spec in self._rows:
                self._progress.remove_task(self._rows.pop(spec))
        elif kind == "progress" and spec in self.running:
            self.running[spec] = int(result)
            if spec in self._rows:
                self._progress.update(self._rows[spec], info=f"step {int(result)}")
        if kind in ("start", "done"):
            self._refresh()
        if not self.live and now - self.last_line >= self.interval_s:
            self._line()

    # -- display -----------------------------------------------------------------------------------------
    def eta_s(self) -> float | None:
        left = self.total - self.already - self.done
        if left <= 0:
            return 0.0
        if not self.finished_s:
            return None
        in_flight = max(1, len(self.running))
        return sum(self.finished_s) / len(self.finished_s) * left / in_flight

    def _info(self) -> str:
        eta = self.eta_s()
        return (f"done · running {len(self.running)} · failed {self.failed} · ETA "
                f"{_hms(eta) if eta is not None else '?'}")

    def _refresh(self) -> None:
        if self._progress is not None:
            self._progress.update(self._task, total=self.total or None, completed=self.already + self.done,
                                  info=self._info())

    def _line(self, final: bool = False) -> None:
        self.last_line = time.monotonic()
        running = ", ".join(f"{s.label} step {step}" for s, step in sorted(self.running.items(),
                                                                             key=lambda kv: kv[0].key))
        what = "finished" if final else "progress"
        self.console.print(f"[{_hms(self.last_line - self.t0)}] {what}: {self.already + self.done}/{self.total} "
                           f"trials done, {len(self.running)} running"
                           + (f" ({running})" if running else "") + f", {self.failed} failed"
                           + ("" if final else f", ETA {_hms(e) if (e := self.eta_s()) is not None else '?'}"),
                           soft_wrap=True, markup=False, highlight=False)


@contextmanager
def vanishes_on_error(progress: Any) -> Iterator[None]:
    """Inside a ``rich.progress.Progress`` block: when the block raises, the bar is not left (nor,
    without a terminal, printed once) above the one error line."""
    try:
        yield
    except BaseException:
        progress.live.transient = True
        progress.live.stop()
        progress.disable = True  # Progress.stop would print an empty line without a terminal
        raise


@contextmanager
def bar(label: str, text: str, total: int | None = None, /, **fields: Any) -> Iterator[Callable[..., None]]:
    """A progress bar on stderr (label, bar, done/total, ``text`` with ``fields``, time); yields its update."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TextColumn(text), TimeElapsedColumn())
    with Progress(*columns, console=Console(stderr=True)) as progress, vanishes_on_error(progress):
        task = progress.add_task(label, total=total, **fields)
        yield lambda **kw: progress.update(task, **kw)


@contextmanager
def stage_bar(label: str, first: str, console: Console) -> Iterator[Callable[[str], None]]:
    """A transient bar of stages on ``console`` (label, bar, count, the stage, time) that starts at
    stage ``first``; yields ``stage(name)``, which names the next stage and counts one."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn(f"[bold]{label}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[stage]}"),
               TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True) as progress, vanishes_on_error(progress):
        task = progress.add_task(label, total=None, stage=first)

        def stage(name: str) -> None:
            progress.update(task, stage=name)
            progress.advance(task)

        yield stage
