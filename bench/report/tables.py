"""summary.md, summary.csv and paired.csv."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from bench.files import atomic_path, atomic_write_text
from bench.report.aggregate import SummaryRow, _ranges
from bench.report.load import ReportData
from bench.report.spec import FINALS, HIGHER_IS_BETTER, REFERENCE
from bench.report.stats import FEW_PAIRS, Paired


def _f(v: float, digits: int = 4) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{digits}g}"


def _ci(st: tuple[float, float, float, int], digits: int = 4) -> str:
    m, lo, hi, n = st
    if n == 0:
        return "–"
    if not math.isfinite(lo):
        return _f(m, digits)
    return f"{_f(m, digits)} [{_f(lo, digits)}, {_f(hi, digits)}]"


def _p(p: float) -> str:
    if not math.isfinite(p):
        return "–"
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def write_tables(data: ReportData, rows: list[SummaryRow], pairs: list[Paired], notes: list[str],
                 out: Path, figures: list[Path], rrd: bool = False, reference: str = REFERENCE) -> list[Path]:
    label = dict(FINALS)
    with atomic_path(out / "summary.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["map_size", "policy", "quantity", "n", "mean", "ci95_low", "ci95_high"])
        for r in rows:
            for q, _ in FINALS:
                m, lo, hi, n = r.stats[q]
                w.writerow([f"{r.map_size:g}", r.policy, q, n, _c(m), _c(lo), _c(hi)])
            for q, v, n in (("trials_done", r.n_done, r.n_done), ("trials_failed", r.n_failed, r.n_failed),
                            ("reached_target", r.reached, r.n_done),
                            ("decision_time_median_s", r.decision_median_s, r.n_decisions),
                            ("decision_time_p90_s", r.decision_p90_s, r.n_decisions)):
                w.writerow([f"{r.map_size:g}", r.policy, q, n, _c(v), "", ""])
    with atomic_path(out / "paired.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["map_size", "policy", "reference", "quantity", "n_pairs", "mean_difference", "t_ci95_low",
                    "t_ci95_high", "t_p", "t_p_holm", "wilcoxon_p", "wilcoxon_p_holm", "left_out_trials",
                    "margin", "margin_abs", "t_ci90_low", "t_ci90_high", "tost_p", "tost_p_holm", "verdict"])
        for p in pairs:
            w.writerow([f"{p.map_size:g}", p.policy, p.reference, p.quantity, p.n, _c(p.mean), _c(p.ci_low),
                        _c(p.ci_high), _c(p.p_t), _c(p.p_t_holm), _c(p.p_wilcoxon), _c(p.p_wilcoxon_holm),
                        " ".join(str(k) for k in p.left_out), _c(p.margin), _c(p.delta), _c(p.tost_low),
                        _c(p.tost_high), _c(p.p_tost), _c(p.p_tost_holm), p.verdict])

    md = ["# explore-bench report", ""]
    md.append("Runs (tables only):")
    md.append("")
    for run in data.runs:
        req = run["request"]
        sizes = ",".join(f"{s:g}" for s in req.get("map_sizes", []))
        md.append(f"- `{run['name']}`: status {run['status']}, {req.get('trials')} trials × policies "
                  f"{','.join(req.get('policies', []))} × map sizes {sizes}"
                  f" m, profile {req.get('profile')}, seed {req.get('seed')}; trials {run['counts']}")
    md += ["", "Means over the finished trials with Student-t 95 % confidence intervals in brackets (clipped to "
           "the range a quantity can take). "
           "*to target*: the first step at which the explored fraction exceeds the target "
           f"({', '.join(f'{s:g} m: {t:g}' for s, t in sorted(data.targets.items()))}), "
           "over the trials that reached it. "
           "Decision time: median and 90th percentile over every decision of the policy at that size.", ""]
    cols = ["final_landmark_uncertainty", "final_max_pose_uncertainty", "final_map_entropy", "final_landmark_error",
            "distance", "steps", "distance_to_target", "steps_to_target", "decisions"]
    for size in data.sizes:
        md += [f"## {size:g} m maps", ""]
        md.append("| policy | trials | " + " | ".join(label[c] for c in cols) +
                  " | reached target | decision time median / p90 (ms) | end reasons |")
        md.append("|" + "---|" * (len(cols) + 5))
        for r in [r for r in rows if r.map_size == size]:
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(r.reasons.items()))
            failed = f" (+{r.n_failed} failed)" if r.n_failed else ""
            md.append(f"| {data.label(r.policy)} | {r.n_done}{failed} | " + " | ".join(_ci(r.stats[c]) for c in cols) +
                      f" | {r.reached}/{r.n_done} | {_f(1e3 * r.decision_median_s, 3)} / "
                      f"{_f(1e3 * r.decision_p90_s, 3)} | {reasons} |")
        mine = [p for p in pairs if p.map_size == size]
        if mine:
            md += ["", f"Paired differences against {data.label(reference)} (policy − {reference}, same trial index): "
                   "mean with "
                   "the paired t 95 % interval; paired t-test and Wilcoxon signed-rank p-values, each also "
                   f"Holm-adjusted across all {len(pairs)} comparisons of this report (adj.). "
                   f"Equivalence: two one-sided paired t-tests (TOST) against ± {_f(100 * pairs[0].margin, 3)} % of "
                   f"{reference}'s mean (the margin ±δ in the quantity's unit, the 90 % paired t interval, the TOST "
                   "p-value raw and Holm-adjusted). Verdict, per comparison at α = 0.05: *equivalent* when the 90 % "
                   "interval lies inside ±δ; else *worse* / *better* when the 95 % interval lies wholly on the "
                   f"worse / better side of 0 ({_direction(mine)}); else *inconclusive*.", ""]
            if any(p.n < FEW_PAIRS for p in mine):
                md += [f"> **Warning:** fewer than {FEW_PAIRS} pairs here: the intervals and p-values are rough.",
                       ""]
            md.append("| policy | quantity | pairs | mean difference [95 % CI] | t p (adj.) | Wilcoxon p (adj.) "
                      "| ±δ | 90 % CI | TOST p (adj.) | verdict | left out |")
            md.append("|---|---|---|---|---|---|---|---|---|---|---|")
            for p in mine:
                md.append(f"| {data.label(p.policy)} | {label[p.quantity]} | {p.n} | {_f(p.mean)} "
                          f"[{_f(p.ci_low)}, {_f(p.ci_high)}] | {_p(p.p_t)} ({_p(p.p_t_holm)}) | "
                          f"{_p(p.p_wilcoxon)} ({_p(p.p_wilcoxon_holm)}) | {_f(p.delta)} | "
                          f"[{_f(p.tost_low)}, {_f(p.tost_high)}] | {_p(p.p_tost)} ({_p(p.p_tost_holm)}) | "
                          f"{p.verdict} | {_ranges(p.left_out) if p.left_out else '–'} |")
        md.append("")
    if data.simulator:
        md += [f"[sim]: {', '.join(sorted(data.simulator))} read the true simulator (the ground truth), not only "
               "the belief (docs/policies.md).", ""]
    if notes:
        md += ["## Notes (missing data)", ""] + [f"- {n}" for n in notes] + [""]
    md += ["## Files", ""] + [f"- [{p.name}]({p.name})" for p in figures] + \
          ["- [summary.csv](summary.csv), [paired.csv](paired.csv)" + (", report.rrd" if rrd else ""), ""]
    atomic_write_text(out / "summary.md", "\n".join(md))
    return [out / "summary.md", out / "summary.csv", out / "paired.csv"]


def _direction(pairs: list[Paired]) -> str:
    higher = sorted({p.quantity for p in pairs} & HIGHER_IS_BETTER)
    return "lower is better for every quantity here" if not higher else \
        f"higher is better for {', '.join(higher)}, lower for the others"


def _c(v: float) -> str:
    return "" if v is None or not math.isfinite(v) else repr(float(v))
