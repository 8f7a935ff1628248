"""What the report shows: the reference policy, policy order and colours, the curves, the summary
and paired quantities, the map sizes of each figure (one place to change any of them)."""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

#: The reference policy of the paired comparisons.
REFERENCE = "em"

#: Plot and table order of the known policies (others follow alphabetically).
POLICY_ORDER = ("nearest", "random", "em", "gcn", "gnn")
#: Okabe and Ito's colour-blind-safe palette, without its yellow and sky blue (contrast on white
#: under 3:1) and with random's orange darkened to an amber (2.2:1 -> 3.5:1): fixed colours for the
#: built-in policies ...
COLORS = {"nearest": "#0072B2", "random": "#C17A00", "em": "#009E73", "gcn": "#D55E00", "gnn": "#CC79A7"}
#: ... and five dark tones for any other policy (black, indigo, wine, brown, grey; each at least
#: 3:1 against white, tests/bench/test_report_figures.py), so ten policies stay apart.
SPARE_COLORS = ("#000000", "#332288", "#882255", "#6F4E37", "#5F5F5F")


def color(policy: str) -> str:
    """The preferred colour of a policy: its fixed one, or a spare chosen by a stable hash of its name."""
    return COLORS.get(policy) or SPARE_COLORS[zlib.crc32(policy.encode()) % len(SPARE_COLORS)]


def colors(policies: list[str]) -> dict[str, str]:
    """The colour of each policy of one report: its preferred colour (``color``) unless another
    policy of the report already has it, then the next free spare (in name order), so up to
    5 + len(SPARE_COLORS) policies never share a colour; beyond that spares repeat."""
    out = {p: COLORS[p] for p in policies if p in COLORS}
    taken = set(out.values())
    for p in sorted(set(policies) - set(out)):
        start = SPARE_COLORS.index(color(p))
        free = [SPARE_COLORS[(start + i) % len(SPARE_COLORS)] for i in range(len(SPARE_COLORS))]
        out[p] = next((c for c in free if c not in taken), color(p))
        taken.add(out[p])
    return out


#: Curves of Fig. 4a-c: steps.parquet column and axis label.
CURVES = (("landmark_uncertainty", "average landmark uncertainty (m²)"),
          ("max_pose_uncertainty", "max pose uncertainty (m² + rad²)"),
          ("map_entropy", "map entropy (nats)"))
#: Final metrics of the summary: trials.parquet column (or derived quantity), label.
FINALS = (("final_landmark_uncertainty", "landmark uncertainty (m²)"),
          ("final_max_pose_uncertainty", "max pose uncertainty"),
          ("final_map_entropy", "map entropy (nats)"),
          ("final_landmark_error", "landmark error (m)"),
          ("final_explored", "explored"),
          ("distance", "distance (m)"),
          ("steps", "steps"),
          ("distance_to_target", "distance to target (m)"),
          ("steps_to_target", "steps to target"),
          ("decisions", "decisions"),
          ("decision_time_mean_s", "mean decision time (s)"))
#: Quantities compared pairwise against EM.
PAIRED = ("final_landmark_uncertainty", "final_max_pose_uncertainty", "final_map_entropy", "final_landmark_error",
          "distance", "steps", "distance_to_target", "decisions", "decision_time_mean_s")
#: Quantities where higher is better (every other one of PAIRED: lower is better); the verdict's direction.
HIGHER_IS_BETTER = frozenset({"final_explored"})
#: The default equivalence margin of the paired comparisons: a fraction of |the reference's mean|
#: (``report --margin``).
MARGIN = 0.15
FIG5_SIZES = (60.0, 80.0, 100.0)
FIG4D_SIZES = (40.0, 60.0, 80.0, 100.0)
GRID_POINTS = 200
NONNEGATIVE = (0.0, math.inf)
#: The range each quantity can take: intervals and bands are clipped to it (absent: unbounded).
RANGES: dict[str, tuple[float, float]] = {
    **{q: NONNEGATIVE for q in ("final_landmark_uncertainty", "final_max_pose_uncertainty", "final_landmark_error",
                                "distance", "steps", "distance_to_target", "steps_to_target", "decisions",
                                "decision_time_mean_s", "landmark_uncertainty", "max_pose_uncertainty")},
    "final_explored": (0.0, 1.0),
}
APPLICATION_ID = "explore_bench_report"
#: Config sections that do not change the worlds (only what a policy does in them).
POLICY_SECTIONS = frozenset({"em", "graph"})


@dataclass(frozen=True)
class Style:
    """How the figures look (``report --figure-width``, ``--font-size``, ``--log-y``; the CLI reads
    its defaults here): the width in inches (the height follows each figure's layout), the base
    font size, and a log scale for the uncertainty axes of Fig. 6."""

    width_in: float = 7.16
    font_size: float = 8.0
    log_y: bool = False

    def __post_init__(self) -> None:
        if not (1.0 <= self.width_in <= 40.0) or not (4.0 <= self.font_size <= 40.0):
            raise ValueError("--figure-width must be in [1, 40] inches and --font-size in [4, 40] points")
