"""The aggregated curves as a Rerun recording (report.rrd)."""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import numpy as np

from bench.recorder import recording_bytes, write_recording
from bench.report.aggregate import axis_grid, curve, summarize
from bench.report.load import ReportData
from bench.report.spec import APPLICATION_ID, CURVES


def write_rrd(data: ReportData, path: Path) -> None:
    """The aggregated curves as scalar series: ``curves/<L>m/<metric>/by_step/<policy>/{mean,low,high}``
    on timeline ``step`` and ``.../by_distance/...`` on timeline ``distance_cm`` (centimetres of
    travel), and ``decision_time/<policy>/{mean,median,p90}`` on timeline ``map_size_m``."""
    import rerun as rr

    names = ",".join(sorted(r["name"] for r in data.runs))
    rec_id = str(uuid.uuid5(uuid.NAMESPACE_URL, f"explore-bench-report|{names}"))
    write_recording(path, recording_bytes(APPLICATION_ID, rec_id, lambda rec: _send(rr, data, names, rec)))


def _send(rr, data: ReportData, names: str, rec) -> None:
    rec.send_recording_name(f"report over {names}")
    for size in data.sizes:
        for by, timeline in (("step", "step"), ("distance", "distance_cm")):
            grid = axis_grid(data, size, by)
            seq = grid.astype(np.int64) if by == "step" else np.round(grid * 100).astype(np.int64)
            seq, first = np.unique(seq, return_index=True)
            for metric, _ in CURVES:
                for pol in data.policies(size):
                    cv = curve(data, size, pol, metric, by, grid)
                    if cv is None:
                        continue
                    base = f"curves/{size:g}m/{metric}/by_{by}/{pol}"
                    for part, vals in (("mean", cv.mean), ("low", cv.low), ("high", cv.high)):
                        rec.send_columns(f"{base}/{part}", indexes=[rr.TimeColumn(timeline, sequence=seq)],
                                         columns=rr.Scalars.columns(scalars=np.asarray(vals, float)[first]))
    for row in summarize(data):
        base = f"decision_time/{row.policy}"
        m = row.stats["decision_time_mean_s"][0]
        rec.set_time("map_size_m", sequence=int(round(row.map_size)))
        for part, v in (("mean", m), ("median", row.decision_median_s), ("p90", row.decision_p90_s)):
            if math.isfinite(v):
                rec.log(f"{base}/{part}", rr.Scalars(float(v)))
