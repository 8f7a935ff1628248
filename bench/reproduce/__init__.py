"""``explore-bench reproduce``: a whole published experiment in one command.

A plan (``paper.toml``, ``lab.toml`` beside this module, or a TOML file of the same form) declares the
run folders of docs/reproducing.md (profile, root seed, per run its name, policies, map sizes and
trials), where their committed report is (``summary.csv`` and ``paired.csv``) and whether to record.
``reproduce`` plans every run with ``bench.runner.plan_run`` (all of them validated before anything
runs), executes them one after the other with ``bench.runner.execute`` under one progress display
(so a folder already there is resumed or grown, and Ctrl-C then the same command finishes the
rest), builds one report over all of them (``bench.report.build_report``) and compares it with the
committed numbers (``compare_reports``):

* per map size, policy and quantity of ``summary.csv``: whether the new mean lies inside the
  committed 95 % interval (with fewer trials than committed, a partial check: whether the new mean's
  own 95 % t interval overlaps the committed one; a single trial has none: "too few trials");
* per paired comparison of ``paired.csv``: whether the committed verdict comes out the same. A
  verdict is "higher" or "lower" (policy minus reference, by the sign of the mean difference) when
  the Holm-adjusted paired t p-value is below ``ALPHA``, else "level". With fewer pairs than
  committed but at least ``FEW_PAIRS``, a significant verdict must keep its sign and a level one stay
  level; under ``FEW_PAIRS`` pairs (and fewer than committed) it is not compared ("too few pairs").

Wall-clock quantities (decision times) depend on the machine and are never compared. The plan
station sits beside ``runner`` and ``report`` (it drives both) rather than among the measurement
tools of ``bench/tools``, and keeps its plan files as package data next to its code.
"""

from __future__ import annotations

import csv
import json
import math
import shlex
import tomllib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

from bench.errors import Interrupted, UsageError
from bench.report.spec import FINALS
from bench.requests import ExecutorRequest, as_json, check

__all__ = ["ALPHA", "PLANS", "Plan", "PlannedRun", "Comparison", "ReproduceOutcome", "load_plan", "compare_reports",
           "reproduce"]

#: The built-in plans (files ``<name>.toml`` of this package).
PLANS = ("paper", "lab")
#: Significance level of a verdict (Holm-adjusted paired t p-value).
ALPHA = 0.05
#: Quantities that measure the machine, not the science: never compared.
WALL_CLOCK = frozenset({"decision_time_mean_s", "decision_time_median_s", "decision_time_p90_s"})
#: Relative slack of "inside the interval" (the same trials give the same mean up to summation order).
RTOL = 1e-9
#: The repository root of this checkout (the built-in plans' committed numbers are relative to it).
ROOT = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class PlannedRun:
    """One run folder of a plan: ``explore-bench run --name NAME --policies ... --map-sizes ... --trials N``."""

    name: str
    policies: tuple[str, ...]
    map_sizes: tuple[float, ...]
    trials: int


@dataclass(frozen=True)
class Plan:
    """A whole experiment: its runs (same profile and root seed, so one report merges them), whether
    they record ``.rrd`` files, and the folder of the committed report they must reproduce."""

    name: str
    profile: str
    seed: int
    runs: tuple[PlannedRun, ...]
    committed: Path
    record: bool = False

    @property
    def trials(self) -> int:
        """The largest trial count of its runs (the most ``--trials`` may ask)."""
        return max(r.trials for r in self.runs)


def load_plan(which: str | Path) -> Plan:
    """A built-in plan by name (``paper``, ``lab``; its committed folder is relative to the repository
    root) or a plan file (``*.toml``; relative to the file's folder). UsageError on anything else."""
    text: str
    if str(which) in PLANS:
        text, name, base = resources.files(__package__).joinpath(f"{which}.toml").read_text(), str(which), ROOT
    else:
        path = Path(which)
        if path.suffix != ".toml" or not path.is_file():
            raise UsageError(f"unknown plan {str(which)!r}; known: {', '.join(PLANS)}, or a plan file (.toml)")
        text, name, base = path.read_text(), path.stem, path.resolve().parent
    try:
        doc = tomllib.loads(text)
        runs = tuple(PlannedRun(str(r["name"]), tuple(str(p) for p in r["policies"]),
                                tuple(float(s) for s in r["map_sizes"]), int(r["trials"])) for r in doc["runs"])
        plan = Plan(name, str(doc["profile"]), int(doc["seed"]), runs, base / str(doc["committed"]),
                    bool(doc.get("record", False)))
    except (tomllib.TOMLDecodeError, KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"plan {which}: not a valid plan ({type(exc).__name__}: {exc})") from None
    if not runs or min(r.trials for r in runs) < 1:
        raise UsageError(f"plan {which}: it needs at least one run, each of at least one trial")
    return plan


# -- the comparison -----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MeanCheck:
    """One (map size, policy, quantity) of summary.csv: committed mean and interval against the new one."""

    map_size: float
    policy: str
    quantity: str
    committed_n: int
    committed_mean: float
    committed_low: float
    committed_high: float
    n: int | None = None            # None: missing from the new report
    mean: float | None = None
    low: float | None = None
    high: float | None = None
    rule: str = "inside"            # "inside" (the new mean in the committed interval) or "overlap" (partial)
    agrees: bool | None = False     # None: too few trials to compare (one, where more were committed)
    note: str = ""


@dataclass(frozen=True)
class VerdictCheck:
    """One paired comparison of paired.csv: the committed verdict against the new one."""

    map_size: float
    policy: str
    reference: str
    quantity: str
    committed_pairs: int
    committed_mean: float
    committed_p: float
    committed_verdict: str
    pairs: int | None = None
    mean: float | None = None
    p: float | None = None
    verdict: str | None = None
    agrees: bool | None = False     # None: too few pairs to compare
    note: str = ""


@dataclass
class Comparison:
    committed: Path
    report: Path
    means: list[MeanCheck] = field(default_factory=list)
    verdicts: list[VerdictCheck] = field(default_factory=list)

    @property
    def differences(self) -> list[MeanCheck | VerdictCheck]:
        checks: list[MeanCheck | VerdictCheck] = [*self.means, *self.verdicts]
        return [c for c in checks if c.agrees is False]

    @property
    def too_few(self) -> list[VerdictCheck]:
        """The committed verdicts with too few pairs to compare."""
        return [v for v in self.verdicts if v.agrees is None]

    @property
    def too_few_trials(self) -> list[MeanCheck]:
        """The committed means with too few new trials to compare (one, against more)."""
        return [m for m in self.means if m.agrees is None]

    @property
    def agrees(self) -> bool:
        return not self.differences

    def to_dict(self) -> dict[str, Any]:
        def clean(d: dict[str, Any]) -> dict[str, Any]:
            return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in d.items()}

        return {"committed": str(self.committed), "report": str(self.report), "agrees": self.agrees,
                "alpha": ALPHA, "counts": self.counts(),
                "differences": [describe(c) for c in self.differences],
                "too_few_pairs": [describe(v) for v in self.too_few],
                "too_few_trials": [describe(m) for m in self.too_few_trials],
                "means": [clean(asdict(m)) for m in self.means],
                "verdicts": [clean(asdict(v)) for v in self.verdicts]}

    def counts(self) -> dict[str, int]:
        return {"means": len(self.means), "means_agree": sum(m.agrees is True for m in self.means),
                "too_few_trials": len(self.too_few_trials),
                "verdicts": len(self.verdicts), "verdicts_agree": sum(v.agrees is True for v in self.verdicts),
                "too_few_pairs": len(self.too_few), "differences": len(self.differences)}


def _read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _num(text: str | None) -> float:
    return float(text) if text not in (None, "") else math.nan


def verdict(mean: float, p_holm: float) -> str:
    """'higher' or 'lower' (policy minus reference) when significant at ``ALPHA`` after Holm, else 'level'."""
    if not (math.isfinite(p_holm) and p_holm < ALPHA and math.isfinite(mean)) or mean == 0:
        return "level"
    return "higher" if mean > 0 else "lower"


def _inside(x: float, low: float, high: float) -> bool:
    slack = RTOL * max(abs(low), abs(high), 1e-300)
    return math.isfinite(x) and low - slack <= x <= high + slack


def _mean_check(c: dict[str, str], new: dict[str, str] | None) -> MeanCheck:
    base = MeanCheck(float(c["map_size"]), c["policy"], c["quantity"], int(c["n"]), _num(c["mean"]),
                     _num(c["ci95_low"]), _num(c["ci95_high"]))
    if new is None or int(new["n"]) == 0:
        return replace(base, note="missing from the new report")
    n, mean, low, high = int(new["n"]), _num(new["mean"]), _num(new["ci95_low"]), _num(new["ci95_high"])
    got = replace(base, n=n, mean=mean, low=low, high=high)
    lo, hi = base.committed_low, base.committed_high
    if not (math.isfinite(lo) and math.isfinite(hi)):  # a committed single trial: the same value
        lo = hi = base.committed_mean
    if n < base.committed_n and n < 2:
        return replace(got, rule="overlap", agrees=None,
                       note=f"too few trials to compare ({n} of {base.committed_n}: no interval)")
    if n < base.committed_n and math.isfinite(low) and math.isfinite(high):
        ok = low <= hi + RTOL * abs(hi) and high >= lo - RTOL * abs(lo)
        return replace(got, rule="overlap", agrees=ok,
                       note="" if ok else "the new interval does not overlap the committed one")
    ok = _inside(mean, lo, hi)
    return replace(got, agrees=ok, note="" if ok else "the new mean is outside the committed interval")


def _verdict_check(c: dict[str, str], new: dict[str, str] | None) -> VerdictCheck:
    cm, cp = _num(c["mean_difference"]), _num(c["t_p_holm"])
    base = VerdictCheck(float(c["map_size"]), c["policy"], c["reference"], c["quantity"], int(c["n_pairs"]), cm, cp,
                        verdict(cm, cp))
    if new is None or int(new["n_pairs"]) == 0:
        return replace(base, note="missing from the new report")
    n, m, p = int(new["n_pairs"]), _num(new["mean_difference"]), _num(new["t_p_holm"])
    from bench.report.stats import FEW_PAIRS  # here: the request above is read by the CLI without numpy

    v, want, of = verdict(m, p), base.committed_verdict, base.committed_pairs
    got = replace(base, pairs=n, mean=m, p=p, verdict=v)
    if n >= of:
        ok = v == want
        return replace(got, agrees=ok, note="" if ok else f"committed {want}, now {v}")
    if n < FEW_PAIRS:
        return replace(got, agrees=None, note=f"too few pairs to compare ({n} of {of}, under {FEW_PAIRS})")
    if want == "level":
        ok = v == "level"
    else:  # fewer pairs: less power, so the sign must hold but significance need not
        ok = math.isfinite(m) and m != 0 and (m > 0) == (want == "higher")
    return replace(got, agrees=ok, note=f"fewer pairs ({n} of {of}): "
                   + ("sign kept" if ok else f"committed {want}, now {v} (mean {m:+.4g})"))


def compare_reports(committed: Path | str, report: Path | str) -> Comparison:
    """Compare the report folder ``report`` with the committed one (both hold summary.csv and
    paired.csv); see the module doc for the rules. Rows only the new report has are ignored."""
    committed, report = Path(committed), Path(report)
    out = Comparison(committed, report)
    new_summary = {(float(r["map_size"]), r["policy"], r["quantity"]): r for r in _read_csv(report / "summary.csv")}
    means = {q for q, _ in FINALS} - WALL_CLOCK  # the counts and decision-time percentiles have no interval
    for c in _read_csv(committed / "summary.csv"):
        if c["quantity"] in means and int(c["n"]) > 0:
            out.means.append(_mean_check(c, new_summary.get((float(c["map_size"]), c["policy"], c["quantity"]))))
    new_paired = {(float(r["map_size"]), r["policy"], r["reference"], r["quantity"]): r
                  for r in _read_csv(report / "paired.csv")}
    for c in _read_csv(committed / "paired.csv"):
        if c["quantity"] in WALL_CLOCK or int(c["n_pairs"]) == 0:
            continue
        out.verdicts.append(_verdict_check(c, new_paired.get((float(c["map_size"]), c["policy"], c["reference"],
                                                              c["quantity"]))))
    return out


def _g(v: float | None, digits: int = 4) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{digits}g}"


def describe(c: MeanCheck | VerdictCheck) -> str:
    """One line naming a check and its outcome: "40 m random distance: ..."."""
    where = f"{c.map_size:g} m {c.policy} {c.quantity}"
    if isinstance(c, MeanCheck):
        return (f"{where}: committed {_g(c.committed_mean)} [{_g(c.committed_low)}, {_g(c.committed_high)}] "
                f"(n {c.committed_n}), now {_g(c.mean)} [{_g(c.low)}, {_g(c.high)}] (n {c.n if c.n is not None else 0})"
                + (f": {c.note}" if c.note else ""))
    return (f"{where} vs {c.reference}: committed {c.committed_verdict} ({_g(c.committed_mean)}, p adj. "
            f"{_g(c.committed_p, 2)}, {c.committed_pairs} pairs), now {c.verdict or '–'} ({_g(c.mean)}, p adj. "
            f"{_g(c.p, 2)}, {c.pairs if c.pairs is not None else 0} pairs)" + (f": {c.note}" if c.note else ""))


def _result(agrees: bool | None, few: str = "too few pairs") -> str:
    return {True: "agrees", False: "DIFFERS", None: few}[agrees]


def table(comparison: Comparison) -> list[str]:
    """The whole comparison as two Markdown tables (comparison.md)."""
    from bench.report.stats import FEW_PAIRS

    cmp = comparison
    k = cmp.counts()
    lines = [f"# Comparison with the committed numbers ({cmp.committed})", "",
             f"{'Everything agrees' if cmp.agrees else str(k['differences']) + ' differences'}: "
             f"{k['means_agree']} of {k['means']} means, {k['verdicts_agree']} of {k['verdicts']} verdicts"
             + (f"; not compared: {k['too_few_trials']} means with too few trials, {k['too_few_pairs']} verdicts with "
                "too few pairs" if k["too_few_trials"] or k["too_few_pairs"] else "") + ".", "",
             "Means: the new mean inside the committed 95 % interval (rule `inside`); with fewer trials than "
             "committed, the new 95 % t interval overlapping it (rule `overlap`). Decision times are not compared.",
             "", "| map | policy | quantity | committed [95 % CI] | n | new [95 % CI] | n | rule | result |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m in cmp.means:
        lines.append(f"| {m.map_size:g} | {m.policy} | {m.quantity} | {_g(m.committed_mean)} [{_g(m.committed_low)}, "
                     f"{_g(m.committed_high)}] | {m.committed_n} | {_g(m.mean)} [{_g(m.low)}, {_g(m.high)}] | "
                     f"{m.n if m.n is not None else '–'} | {m.rule} | {_result(m.agrees, 'too few trials')} |")
    lines += ["", f"Verdicts (policy − reference, paired t, Holm-adjusted p < {ALPHA:g}: higher or lower, else "
              f"level); with fewer pairs than committed the sign of a significant verdict must hold, and under "
              f"{FEW_PAIRS} pairs it is not compared.", "",
              "| map | policy | reference | quantity | committed | pairs | new | pairs | result |",
              "|---|---|---|---|---|---|---|---|---|"]
    for v in cmp.verdicts:
        lines.append(f"| {v.map_size:g} | {v.policy} | {v.reference} | {v.quantity} | {v.committed_verdict} "
                     f"({_g(v.committed_mean)}, p {_g(v.committed_p, 2)}) | {v.committed_pairs} | {v.verdict or '–'} "
                     f"({_g(v.mean)}, p {_g(v.p, 2)}) | {v.pairs if v.pairs is not None else '–'} | "
                     f"{_result(v.agrees)} |")
    return lines + [""]


# -- the command ---------------------------------------------------------------------------------------------

@dataclass
class ReproduceOutcome:
    plan: Plan
    runs: list[Path]
    report: Path
    comparison: Comparison
    failed: list[str]  # "label: error" of every failed trial

    @property
    def ok(self) -> bool:
        return self.comparison.agrees and not self.failed

    def lines(self) -> list[str]:
        """What ``reproduce`` prints: the failed trials, the differences, what was not compared, and
        the verdict line."""
        cmp, k = self.comparison, self.comparison.counts()
        few = (f"; not compared: {k['too_few_trials']} means (too few trials), {k['too_few_pairs']} verdicts "
               "(too few pairs)" if k["too_few_trials"] or k["too_few_pairs"] else "")
        return [*(f"failed: {f}" for f in self.failed), *(f"differs: {describe(c)}" for c in cmp.differences),
                *(f"not compared: {describe(m)}" for m in cmp.too_few_trials),
                *(f"not compared: {describe(v)}" for v in cmp.too_few),
                f"{'agrees' if cmp.agrees else 'DIFFERS'}: {k['means_agree']} of {k['means']} means and "
                f"{k['verdicts_agree']} of {k['verdicts']} verdicts agree with {cmp.committed}{few}; report "
                f"{self.report} (comparison.md, comparison.json)"]

    def to_json(self) -> str:
        """``reproduce --json``: the comparison, the run folders and the failed trials."""
        return json.dumps({**self.comparison.to_dict(), "runs": [str(p) for p in self.runs], "failed": self.failed},
                          indent=2, allow_nan=False)


#: At most this many trials per run of ``--trials`` (as ``run --trials``).
MAX_TRIALS = 100_000


@dataclass(frozen=True)
class ReproduceRequest:
    """``explore-bench reproduce``: the plan ``which`` (``paper``, ``lab`` or a plan file), at most
    ``trials`` trials per run (None: the plan's), run folders and ``<plan>-report/`` under ``out``,
    on ``executor``; ``committed``: the report to compare with (None: the plan's). The one home of
    the command's defaults and bounds (the count of the plan is checked when it is loaded)."""

    which: str
    trials: int | None = None
    out: Path = Path("recordings")
    executor: ExecutorRequest = ExecutorRequest("local")
    committed: Path | None = None

    def __post_init__(self) -> None:
        if self.trials is not None:
            check(1 <= self.trials <= MAX_TRIALS, "--trials", f"in [1, {MAX_TRIALS}]", self.trials)


def command_line(request: ReproduceRequest) -> str:
    """The command that resumes ``request``."""
    ex = request.executor
    args = ["explore-bench", "reproduce", str(request.which), "--out", str(request.out), "--executor", ex.name]
    if request.trials is not None:
        args += ["--trials", str(request.trials)]
    if ex.workers is not None:
        args += ["--workers", str(ex.workers)]
    if ex.address is not None:
        args += ["--address", ex.address]
    if request.committed is not None:
        args += ["--committed", str(request.committed)]
    return shlex.join(args)


def reproduce(request: ReproduceRequest, progress: Any = None, note: Callable[[str], None] | None = None,
              argv: list[str] | None = None, plan: Plan | None = None) -> ReproduceOutcome:
    """Run the request's plan (or ``plan``, already loaded), report, and compare. ``trials``: at
    most that many trials per run (a partial check; a folder that holds more keeps them all).
    ``progress``: a ``bench.progress.RunProgress`` (entered) for the whole plan. ``note(line)`` gets
    the runs' notes. UsageError before anything is written for bad input; Interrupted (with the
    command that resumes) on a stop signal. ``comparison.json`` records the request."""
    from bench.report import build_report
    from bench.run_request import RunOptions
    from bench.runner import execute, plan_run, release, start_executor

    plan = plan if plan is not None else load_plan(request.which)
    trials, ex = request.trials, request.executor
    if trials is not None and not (1 <= trials <= plan.trials):
        raise UsageError(f"--trials must be between 1 and {plan.trials} (the plan's count), got {trials}")
    where = Path(request.committed) if request.committed is not None else plan.committed
    missing = [f for f in ("summary.csv", "paired.csv") if not (where / f).is_file()]
    if missing:
        raise UsageError(f"the committed numbers are missing: no {' or '.join(missing)} in {where}")
    out = Path(request.out)
    say = note or (lambda _line: None)
    plans = [plan_run(RunOptions(trials=min(r.trials, trials or r.trials), policies=tuple(r.policies),
                                 map_sizes=tuple(float(s) for s in r.map_sizes), profile=plan.profile, seed=plan.seed,
                                 out=out, name=r.name, executor=ExecutorRequest(ex.name, ex.workers, ex.address),
                                 record=plan.record))
             for r in plan.runs]
    resume = command_line(request)
    if progress is not None:
        progress.expect(sum(len(p.request.specs()) for p in plans))
    failed: list[str] = []
    for p in plans:
        for line in p.notes:
            say(line)
        if progress is not None:
            progress.where = str(p.path)
        try:
            pool = start_executor(p)
            try:
                outcome = execute(p, on_event=progress.on_event if progress is not None else None,
                                  on_plan=progress.on_plan if progress is not None else None, executor=pool, argv=argv)
            finally:
                release(p)
        except Interrupted as exc:
            raise Interrupted(exc.signum, f"interrupted by {_signal_name(exc.signum)} in run {p.name}; finished "
                                          f"trials are kept; resume with: {resume}") from None
        failed += [f"{r.spec.label}: {r.error}" for r in outcome.failed]
    report_dir = out / f"{plan.name}-report"
    build_report([p.path for p in plans], report_dir, rrd=False)
    comparison = compare_reports(where, report_dir)
    from bench.files import atomic_write_text

    atomic_write_text(report_dir / "comparison.md", "\n".join(table(comparison)))
    atomic_write_text(report_dir / "comparison.json", json.dumps({**comparison.to_dict(), "request": as_json(request)},
                                                                 indent=2, allow_nan=False))
    return ReproduceOutcome(plan, [p.path for p in plans], report_dir, comparison, failed)


def _signal_name(signum: int) -> str:
    import signal

    return signal.Signals(signum).name
