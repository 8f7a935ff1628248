"""The performance regression gate (docs/benchmarks.md): run the benchmark suite, divide every round
by the calibration workload timed right before it, and compare the lower quartile of each
benchmark's ratios with the committed baseline (tests/benchmarks/baseline.json).

    python tests/benchmarks/gate.py                      # the gate (what .ci/gate-bench runs)
    python tests/benchmarks/gate.py --update-baseline    # measure 3 runs, write the baseline
    python tests/benchmarks/gate.py --update-baseline --runs-from A.json B.json ...  # from saved runs
    python tests/benchmarks/gate.py --compare RUN.json   # compare a saved pytest-benchmark json

A benchmark fails when its ratio is more than ``--threshold`` (1.5) times its baseline ratio in two
of up to three runs: the full run, then reruns of just the benchmarks that tripped until two runs
agree (noise rarely strikes the same benchmark twice; a real slowdown does every time). A benchmark
with no baseline, or a baseline entry with no benchmark, fails too: the baseline must describe the
suite. Exit codes: 0 pass, 1 a benchmark is slower (or the suite and the baseline disagree), 2 bad
input or the suite itself failed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
BASELINE = HERE / "baseline.json"
THRESHOLD = 1.5
TIMER = "time.process_time"
FORMAT = "explore-bench-perf-baseline/1"


@dataclass(frozen=True)
class Measure:
    """One benchmark of one run: the lower quartile over rounds of round time / calibration time
    (see ``lower_quartile``), the median round time and calibration time (seconds of the run's
    timer), and the recorded sizes."""

    ratio: float
    round_s: float
    calibration_s: float
    rounds: int
    sizes: dict


@dataclass(frozen=True)
class Row:
    name: str
    status: str  # "ok", "slower", "faster", "new", "missing"
    ratio: float | None
    baseline: float | None

    @property
    def change(self) -> float | None:
        return None if self.ratio is None or self.baseline is None else self.ratio / self.baseline


class GateError(Exception):
    """Bad input: an unreadable result or baseline, or one measured with another timer."""


def lower_quartile(values: list[float]) -> float:
    """The 25th percentile (linear interpolation, as numpy's default). Contention on a shared
    machine only ever adds time, so the less disturbed rounds are the lower ones; the quartile
    rather than the minimum keeps one lucky round from deciding (docs/benchmarks.md)."""
    if len(values) == 1:
        return float(values[0])
    return statistics.quantiles(values, n=4, method="inclusive")[0]


def measures(result: dict) -> dict[str, Measure]:
    """Per benchmark (by full test id) of a pytest-benchmark json written with --benchmark-json."""
    out: dict[str, Measure] = {}
    for b in result.get("benchmarks", []):
        timer = str(b.get("options", {}).get("timer"))
        if timer.split(".")[-1] != TIMER.split(".")[-1]:  # the json names it without its module
            raise GateError(f"{b['fullname']} was timed with {timer}, the gate needs {TIMER}")
        data = b["stats"].get("data")
        calib = b["extra_info"].get("calibration_s")
        if not data or not calib or len(data) != len(calib):
            raise GateError(f"{b['fullname']} has no paired calibration times (use the calibrated fixture)")
        ratios = [t / c for t, c in zip(data, calib)]
        sizes = {k: v for k, v in b["extra_info"].items() if k != "calibration_s"}
        out[b["fullname"]] = Measure(lower_quartile(ratios), statistics.median(data), statistics.median(calib),
                                     len(data), sizes)
    return out


def compare(current: dict[str, float], baseline: dict[str, float], threshold: float) -> list[Row]:
    """Rows for every benchmark in either: slower when current > threshold x baseline, faster when
    current < baseline / threshold (a note: the baseline should be refreshed), new / missing when
    only one side has it."""
    rows = []
    for name in sorted(set(current) | set(baseline)):
        cur, base = current.get(name), baseline.get(name)
        if base is None:
            status = "new"
        elif cur is None:
            status = "missing"
        elif cur > threshold * base:
            status = "slower"
        elif cur < base / threshold:
            status = "faster"
        else:
            status = "ok"
        rows.append(Row(name, status, cur, base))
    return rows


def verdict(ratios: list[float], baseline: float, threshold: float) -> bool | None:
    """Majority of up to three runs: True (slower) when two are above threshold x baseline, False
    when two are not, None while undecided (one run, or one each way)."""
    above = sum(r > threshold * baseline for r in ratios)
    if above >= 2:
        return True
    if len(ratios) - above >= 2:
        return False
    return None


def decided_ratio(ratios: list[float], baseline: float, threshold: float) -> float:
    """The ratio that stands for a benchmark's runs: the median of three; of two that agree (no third
    run was needed), the one nearer the threshold, so that the reported change never overstates."""
    if len(ratios) == 3:
        return statistics.median(ratios)
    if len(ratios) == 2:
        return min(ratios) if verdict(ratios, baseline, threshold) else max(ratios)
    return ratios[0]


def failed(rows: list[Row]) -> list[Row]:
    return [r for r in rows if r.status in ("slower", "new", "missing")]


def run_suite(out: Path, tests: list[str] | None = None) -> dict:
    """Run the benchmarks (all, or the given test ids) in a fresh single-threaded interpreter."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "pytest", *(tests or [str(HERE)]), "--benchmark-only", f"--benchmark-timer={TIMER}",
           f"--benchmark-json={out}", "--benchmark-columns=min,median,max,rounds", "-p", "no:cacheprovider",
           "-q", "-o", "console_output_style=progress"]
    print("== gate-bench: " + " ".join(cmd[2:]), flush=True)
    rc = subprocess.run(cmd, cwd=ROOT, env=env).returncode
    if rc != 0:
        raise GateError(f"the benchmark suite itself failed (pytest exit code {rc})")
    return json.loads(out.read_text())


def load_baseline(path: Path) -> dict:
    try:
        base = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise GateError(f"cannot read the baseline {path}: {exc}") from None
    if base.get("format") != FORMAT or base.get("timer") != TIMER:
        raise GateError(f"{path} is not a {FORMAT} baseline timed with {TIMER}")
    return base


def table(rows: list[Row], threshold: float, extra: dict[str, str] | None = None) -> str:
    w = max(len(r.name.split("::")[-1]) for r in rows)
    lines = [f"{'benchmark':<{w}}  {'ratio':>8}  {'baseline':>8}  {'change':>7}  status (fails above {threshold:g}x)"]
    for r in rows:
        f = (lambda v: "-" if v is None else f"{v:8.3f}")
        ch = "-" if r.change is None else f"{r.change:6.2f}x"
        note = (extra or {}).get(r.name, "")
        lines.append(f"{r.name.split('::')[-1]:<{w}}  {f(r.ratio):>8}  {f(r.baseline):>8}  {ch:>7}  {r.status}{note}")
    return "\n".join(lines)


def gate(args: argparse.Namespace) -> int:
    base = load_baseline(args.baseline)
    base_ratio = {k: v["ratio"] for k, v in base["benchmarks"].items()}
    args.out.mkdir(parents=True, exist_ok=True)
    if args.compare:
        try:
            first = measures(json.loads(Path(args.compare).read_text()))
        except (OSError, ValueError) as exc:
            raise GateError(f"cannot read {args.compare}: {exc}") from None
    else:
        first = measures(run_suite(args.out / "run1.json"))
    rows = compare({k: m.ratio for k, m in first.items()}, base_ratio, args.threshold)
    print(table(rows, args.threshold))
    tripped = [r.name for r in rows if r.status == "slower"]
    notes: dict[str, str] = {}
    reran = bool(tripped) and not args.compare and not args.no_rerun
    if reran:
        seen = {name: [first[name].ratio] for name in tripped}
        for attempt in (2, 3):
            pending = [n for n in tripped if verdict(seen[n], base_ratio[n], args.threshold) is None]
            if not pending:
                break
            print(f"== gate-bench: {len(pending)} above the threshold; rerun {attempt - 1} of at most 2 of those "
                  "to tell noise from a slowdown (a benchmark fails when 2 of its runs are above)", flush=True)
            again = measures(run_suite(args.out / f"run{attempt}.json", pending))
            for n in pending:
                seen[n].append(again[n].ratio)
        final = {k: m.ratio for k, m in first.items()}
        for name in tripped:
            final[name] = decided_ratio(seen[name], base_ratio[name], args.threshold)
            notes[name] = f" (runs {', '.join(f'{v:.3f}' for v in seen[name])})"
        rows = compare(final, base_ratio, args.threshold)
        print(table(rows, args.threshold, notes))
    bad = failed(rows)
    for r in rows:
        if r.status == "faster":
            print(f"== gate-bench: note: {r.name} is {1 / r.change:.2f}x faster than its baseline; refresh the "
                  "baseline (gate.py --update-baseline) so that the gate keeps its sensitivity")
    for r in bad:
        runs = "in 2 of its runs" if reran else "in its one run (no reruns with --compare or --no-rerun)"
        why = {"slower": f"{r.change:.2f}x its baseline ratio (limit {args.threshold:g}x), {runs}",
               "new": "no baseline: run tests/benchmarks/gate.py --update-baseline and commit baseline.json",
               "missing": "in the baseline but not in the suite: refresh the baseline"}[r.status]
        print(f"== gate-bench: FAILED: {r.name}: {why}", file=sys.stderr)
    return 1 if bad else 0


def update_baseline(args: argparse.Namespace) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    runs = []
    if args.runs_from:  # saved runs of the suite (pytest-benchmark jsons written by this gate)
        for path in args.runs_from:
            try:
                result = json.loads(Path(path).read_text())
            except (OSError, ValueError) as exc:
                raise GateError(f"cannot read {path}: {exc}") from None
            runs.append((measures(result), result))
    for k in range(0 if args.runs_from else args.runs):
        print(f"== gate-bench: baseline run {k + 1} of {args.runs}", flush=True)
        result = run_suite(args.out / f"baseline{k + 1}.json")
        runs.append((measures(result), result))
    if any(set(m) != set(runs[0][0]) for m, _ in runs):
        raise GateError("the runs do not have the same benchmarks")
    names = sorted(runs[0][0])
    bench = {}
    for name in names:
        ms = [m[name] for m, _ in runs]
        bench[name] = {"ratio": statistics.median(m.ratio for m in ms), "runs": [round(m.ratio, 6) for m in ms],
                       "round_s": statistics.median(m.round_s for m in ms),
                       "calibration_s": statistics.median(m.calibration_s for m in ms),
                       "rounds": ms[0].rounds, "sizes": ms[0].sizes}
    last = runs[-1][1]
    cpu = last["machine_info"].get("cpu", {})
    doc = {"format": FORMAT, "timer": TIMER,
           "statistic": "lower quartile over rounds of round time / calibration time; median over runs",
           "made": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "commit": last.get("commit_info", {}).get("id"),
           "machine": {"cpu": cpu.get("brand_raw"), "cores": cpu.get("count"),
                       "python": last["machine_info"].get("python_version")},
           "runs": len(runs), "benchmarks": bench}
    args.baseline.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"== gate-bench: wrote {args.baseline} ({len(bench)} benchmarks, median of {len(runs)} runs)")
    for name in names:
        b = bench[name]
        spread = max(b["runs"]) / min(b["runs"])
        print(f"  {name.split('::')[-1]:<34} ratio {b['ratio']:8.3f}  runs {b['runs']}  max/min {spread:.2f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", type=Path, default=BASELINE)
    ap.add_argument("--threshold", type=float, default=THRESHOLD, help="fail above this x baseline ratio")
    ap.add_argument("--out", type=Path, default=ROOT / ".benchmarks" / "gate", help="where the run jsons go")
    ap.add_argument("--compare", metavar="RUN.json", help="compare a saved run instead of running the suite")
    ap.add_argument("--no-rerun", action="store_true", help="fail on the first run (for measuring the gate)")
    ap.add_argument("--update-baseline", action="store_true", help="measure --runs runs and write the baseline")
    ap.add_argument("--runs", type=int, default=3, help="runs for --update-baseline")
    ap.add_argument("--runs-from", nargs="+", metavar="RUN.json",
                    help="with --update-baseline: take these saved runs instead of measuring new ones")
    args = ap.parse_args(argv)
    if args.threshold <= 1.0 or args.runs < 1:
        print("gate-bench: --threshold must be above 1 and --runs at least 1", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        rc = update_baseline(args) if args.update_baseline else gate(args)
    except GateError as exc:
        print(f"gate-bench: {exc}", file=sys.stderr)
        return 2
    print(f"== gate-bench: {'passed' if rc == 0 else 'FAILED'} in {time.perf_counter() - t0:.0f} s")
    return rc


if __name__ == "__main__":
    sys.exit(main())
