"""What the report shows: the reference policy, policy order and colours, the curves, the summary
and paired quantities, the map sizes of each figure (one place to change any of them)."""

from __future__ import annotations

import math
import zlib

#: The reference policy of the paired comparisons.
REFERENCE = "em"

#: Plot and table order of the known policies (others follow alphabetically).
POLICY_ORDER = ("nearest", "random", "em", "gcn", "gnn")
#: Okabe and Ito's colour-blind-safe palette: fixed colours for the built-in policies ...
COLORS = {"nearest": "#0072B2", "random": "#E69F00", "em": "#009E73", "gcn": "#D55E00", "gnn": "#CC79A7"}
#: ... and the rest of it for any other policy, chosen by a stable hash of its name.
SPARE_COLORS = ("#56B4E9", "#000000", "#F0E442", "#999999")


def color(policy: str) -> str:
    """The colour of a policy in every figure: the same in every report, whatever else ran."""
    return COLORS.get(policy) or SPARE_COLORS[zlib.crc32(policy.encode()) % len(SPARE_COLORS)]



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
