"""Trajectories in formats SLAM tools read: ``explore-bench export RUN --format tum --out DIR``.

TUM (the format of the TUM RGB-D benchmark, read by evo and most SLAM evaluation tools): one line
per pose, ``timestamp tx ty tz qx qy qz qw``. For every finished trial and policy this writes
``DIR/<size>m/trial<k>/<policy>.est.tum`` (the online estimate of each pose, the one steps.parquet
holds) and ``<policy>.true.tum`` (the true pose); the timestamp is the step, z is 0 and the heading
is a rotation about z. ``evo_ape tum true.tum est.tum`` (no alignment) prints as its RMSE the
trial's ``final_trajectory_error`` (docs/metrics.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.errors import UsageError
from bench.files import atomic_write_text
from bench.store import has_tables, read_table
from bench.trials import size_label

FORMATS = ("tum",)


def tum_lines(step: np.ndarray, x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> str:
    """TUM text of a planar trajectory: (T,) arrays; quaternion (0, 0, sin(theta/2), cos(theta/2))."""
    qz, qw = np.sin(theta / 2), np.cos(theta / 2)
    return "".join(f"{int(s)} {a:.9f} {b:.9f} 0 0 0 {c:.9f} {d:.9f}\n" for s, a, b, c, d in zip(step, x, y, qz, qw))


def export_run(run_dir: Path, out: Path, fmt: str = "tum") -> list[Path]:
    """Write the trajectories of every finished trial of ``run_dir`` into ``out``; the files written."""
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if not has_tables(run_dir):
        raise UsageError(f"{run_dir} holds no finished run tables")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is not a folder")
    try:
        trials = read_table(run_dir, "trials", ["map_size", "trial", "policy", "status"]).to_pylist()
        steps = read_table(run_dir, "steps", ["map_size", "trial", "policy", "step", "x", "y", "theta", "true_x",
                                              "true_y", "true_theta"])
    except (OSError, ValueError) as exc:  # a damaged or foreign Parquet file (pyarrow's errors derive from these)
        raise UsageError(f"{run_dir} holds tables that cannot be read: {type(exc).__name__}: {exc}") from None
    cols = {c: steps.column(c).to_numpy(zero_copy_only=False) for c in steps.column_names}
    written: list[Path] = []
    try:
        for t in trials:
            if t["status"] != "done":
                continue
            sel = (cols["map_size"] == t["map_size"]) & (cols["trial"] == t["trial"]) & (cols["policy"] == t["policy"])
            idx = np.flatnonzero(sel)
            idx = idx[np.argsort(cols["step"][idx], kind="stable")]
            base = out / size_label(t["map_size"]) / f"trial{t['trial']}"
            for kind, (x, y, th) in (("est", ("x", "y", "theta")), ("true", ("true_x", "true_y", "true_theta"))):
                path = base / f"{t['policy']}.{kind}.tum"
                atomic_write_text(path, tum_lines(cols["step"][idx], cols[x][idx], cols[y][idx], cols[th][idx]))
                written.append(path)
    except OSError as exc:
        raise UsageError(f"--out {out} cannot be written: {exc.strerror or exc}") from None
    return written
