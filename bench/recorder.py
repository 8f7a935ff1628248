"""The Rerun observer: one ``.rrd`` per trial and policy, with an embedded blueprint.

Entity tree (timeline ``step``; per-decision entities also carry the timeline ``decision``).
Coordinates are the map's (metres, y up); a static transform on ``world`` flips y for the 2D views,
which draw y downwards.

* ``world/bounds`` (static): the square environment E.
* ``world/landmarks/true`` (static), ``world/landmarks/estimate`` and ``world/landmarks/covariance``
  (2-sigma ellipses drawn as closed LineStrips2D: ``rr.Ellipses2D`` has no rotation).
* ``world/robot/{estimate,true}`` (Arrows2D of the heading), ``world/robot/covariance``.
* ``world/trajectory/{estimate,true}`` (LineStrips2D of the whole trajectory at that step).
* ``world/virtual_map/occupancy`` (grey: white free, black occupied) and
  ``world/virtual_map/uncertainty`` (viridis of sqrt(tr Sigma_v / tr Sigma_0)), logged only at the
  steps where they change, placed on the grid by a static transform on ``world/virtual_map``.
* ``world/frontiers`` (candidates coloured by the policy's scores, yellow = best),
  ``world/goal``, ``world/plan`` (robot to goal), one row per decision.
* ``metrics/<name>`` (Scalars, one per StepMetrics field), ``decisions/time_s``,
  ``decisions/n_candidates``, ``decisions/timing/<part>`` (the policy's named parts of the decision
  time, if any) (Scalars), ``log`` (TextLog of decisions, their extras as JSON (DEBUG lines), the
  end of the trial and a SLAM fallback to QR at its step).

Cost. Every callback only copies what it needs into Python lists; the stream is created and all
data is sent with ``send_columns`` when the trial ends (``close``). The whole-trajectory strips
and the landmark ellipses grow with the trial, so each of those series keeps every step until it
holds ``budget_points`` points and then halves its step rate (every 2nd, 4th, ... step, and always
the last one): files stay bounded on long trials. ``time_s`` is the wall time spent in this
observer. The recording is encoded in memory and written by the project's atomic writer (a
temporary name, renamed when complete), never by the SDK's file sink.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from bench.files import atomic_path
from bench.palette import BLUE, GREEN, GREY, ORANGE, RED, VIRIDIS
from bench.tables import extras_json
from explore.metrics import StepMetrics
from explore.records import DecisionRecord, EpisodeStart, EpisodeSummary, StepRecord

APPLICATION_ID = "explore_bench"
METRICS = tuple(f.name for f in fields(StepMetrics))
#: Sigma multiple of the drawn covariance ellipses.
ELLIPSE_SIGMA = 2.0
ELLIPSE_SEGMENTS = 24



def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict -> {"a.b": value}; values that are not bool/int/float/str become JSON text."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        elif isinstance(v, (bool, int, float, str)):
            out[key] = v
        else:
            out[key] = json.dumps(v)
    return out


def ellipse_strips(means: np.ndarray, covs: np.ndarray, sigma: float = ELLIPSE_SIGMA,
                   segments: int = ELLIPSE_SEGMENTS) -> np.ndarray:
    """Closed polylines (N, segments + 1, 2) of the sigma-ellipses of 2x2 covariances (N, 2, 2)
    around means (N, 2), via the closed-form Cholesky factor (x = m + sigma L u, |u| = 1)."""
    t = np.linspace(0.0, 2.0 * math.pi, segments + 1)
    cx, cy = np.cos(t), np.sin(t)
    cx[-1], cy[-1] = cx[0], cy[0]
    a, b, d = covs[:, 0, 0], covs[:, 0, 1], covs[:, 1, 1]
    l11 = np.sqrt(np.maximum(a, 0.0))
    l21 = np.divide(b, l11, out=np.zeros_like(b), where=l11 > 0)
    l22 = np.sqrt(np.maximum(d - l21 * l21, 0.0))
    x = means[:, 0:1] + sigma * l11[:, None] * cx
    y = means[:, 1:2] + sigma * (l21[:, None] * cx + l22[:, None] * cy)
    return np.stack([x, y], axis=-1)


def score_colors(scores: np.ndarray, group: np.ndarray | None = None) -> np.ndarray:
    """RGB (K, 3) uint8: viridis of the scores normalised to [0, 1] within each group (one group
    per decision; yellow is the best); equal scores are mid-scale, non-finite scores grey."""
    s = np.asarray(scores, dtype=float)
    g = np.zeros(s.size, dtype=np.int64) if group is None else np.asarray(group, dtype=np.int64)
    ok = np.isfinite(s)
    n = int(g.max()) + 1 if g.size else 0
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    np.minimum.at(lo, g[ok], s[ok])
    np.maximum.at(hi, g[ok], s[ok])
    span = (hi - lo)[g]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(span > 0, (s - lo[g]) / np.where(span > 0, span, 1.0), 0.5)
    out = VIRIDIS[np.round(np.clip(np.nan_to_num(u, nan=0.5), 0, 1) * 255).astype(np.int64)]
    out[~ok] = GREY
    return out


_STRIP_TYPE = rr.components.LineStrip2DBatch._ARROW_DATATYPE


def strips_array(strips: list[np.ndarray] | np.ndarray) -> pa.Array:
    """LineStrip2D Arrow array of polylines: a list of (n_i, 2) arrays or one (N, n, 2) array, built
    in one go (rerun converts strip by strip, which was most of the logging time)."""
    if isinstance(strips, np.ndarray):
        offsets = np.arange(strips.shape[0] + 1, dtype=np.int32) * strips.shape[1]
        flat = strips.astype(np.float32, copy=False).ravel()
    else:
        lengths = np.fromiter((len(s) for s in strips), dtype=np.int32, count=len(strips))
        offsets = np.zeros(len(strips) + 1, np.int32)
        np.cumsum(lengths, out=offsets[1:])
        flat = np.concatenate(strips).astype(np.float32, copy=False).ravel() if strips else np.empty(0, np.float32)
    inner = pa.FixedSizeListArray.from_arrays(pa.array(flat), type=_STRIP_TYPE.value_type)
    return pa.ListArray.from_arrays(pa.array(offsets), inner, type=_STRIP_TYPE)


RRD_FOOTER = b"RRF2FOOT"


def verify_rrd(path: Path | str) -> None:
    """Check that a recording is complete: it ends with the RRD footer and the SDK reads its
    manifest. Raises OSError(ENOSPC) when the file is cut short and the disk is full, else
    RuntimeError naming what is wrong."""
    import errno
    import warnings

    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - 12))
        tail = f.read()
    problem = None
    if RRD_FOOTER not in tail:
        problem = "no RRD footer (the file is cut short)"
    else:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                from rerun.chunk import RrdReader

                RrdReader(str(path))
        except Exception as exc:  # the SDK's reader says what is wrong
            problem = f"{type(exc).__name__}: {exc}".splitlines()[0]
    if problem is None:
        return
    st = os.statvfs(path.parent)
    if st.f_bavail * st.f_frsize < 1 << 20:
        raise OSError(errno.ENOSPC, f"No space left on device (recording {path.name}: {problem})")
    raise RuntimeError(f"recording {path.name} failed verification: {problem}")


class _Thinned:
    """Rows (step, payload, n_points) kept at every ``stride``-th step; the stride doubles while
    the kept points exceed ``budget``. The newest row is always available as ``last``."""

    def __init__(self, budget: int) -> None:
        self.budget = budget
        self.stride = 1
        self.rows: list[tuple[int, Any, int]] = []
        self.total = 0
        self.last: tuple[int, Any, int] | None = None

    def add(self, step: int, payload: Any, n_points: int) -> None:
        self.last = (step, payload, n_points)
        if step % self.stride:
            return
        self.rows.append(self.last)
        self.total += n_points
        while self.total > self.budget and len(self.rows) > 1:
            self.stride *= 2
            self.rows = [r for r in self.rows if r[0] % self.stride == 0]
            self.total = sum(r[2] for r in self.rows)

    def items(self) -> list[tuple[int, Any, int]]:
        if self.last is not None and (not self.rows or self.rows[-1][0] != self.last[0]):
            return self.rows + [self.last]
        return list(self.rows)


def blueprint(lo: float, hi: float) -> rrb.Blueprint:
    """The layout the recording opens with: two map views (occupancy and virtual-landmark
    uncertainty under the same overlays) and the decision log on the left; one time series per
    metric and the decision time on the right."""
    # The views sit at the root so that the static y-flip on "world" applies: 2D views draw y
    # downwards, the map has y up.
    bounds = rrb.VisualBounds2D(x_range=[lo, hi], y_range=[-hi, -lo])
    occupancy = rrb.Spatial2DView(name="Map: occupancy", origin="/",
                                  contents=["+ /world/**", "- /world/virtual_map/uncertainty"],
                                  visual_bounds=bounds)
    uncertainty = rrb.Spatial2DView(name="Map: virtual-landmark uncertainty", origin="/",
                                    contents=["+ /world/**", "- /world/virtual_map/occupancy"],
                                    visual_bounds=bounds)
    series = [rrb.TimeSeriesView(name=m, origin=f"metrics/{m}") for m in METRICS]
    series.append(rrb.TimeSeriesView(name="decision time (s)", origin="decisions",
                                     contents=["+ $origin/time_s", "+ $origin/timing/**"]))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Tabs(occupancy, uncertainty), rrb.TextLogView(name="decisions", origin="log"),
                         row_shares=[3, 1]),
            rrb.Grid(*series, grid_columns=3),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(timeline="step"),
        collapse_panels=False,
    )


def recording_bytes(application_id: str, recording_id: str, send: Callable[[rr.RecordingStream], None]) -> bytes:
    """The RRD bytes of a recording that ``send`` logs into a fresh stream held in memory
    (``memory_recording``): no file sink, so nothing here waits on a disk (docs/design.md, "The run
    folder"). Every ``.rrd`` of the project (trial recordings, report.rrd) is made this way."""
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    try:
        memory = rec.memory_recording()
        send(rec)
        return memory.drain_as_bytes()  # before disconnect, which drops what the sink holds
    finally:
        rec.disconnect()


def write_recording(path: Path, data: bytes) -> None:
    """Write RRD ``data`` to ``path`` by the one atomic-write rule (a full disk is our own write's
    ENOSPC, at once), verified (``verify_rrd``) before it is renamed into place."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
        verify_rrd(tmp)


class Recorder:
    """Episode observer that writes one Rerun recording to ``path`` when the trial ends.

    ``properties`` maps a property name to a flat-or-nested dict of values; each becomes a recording
    property (``rec.send_property``), alongside "trial" and "summary" that the recorder fills in."""

    def __init__(self, path: Path | str, *, recording_id: str, recording_name: str,
                 properties: dict[str, dict[str, Any]] | None = None, budget_points: int = 150_000) -> None:
        self.path = Path(path)
        self.recording_id = recording_id
        self.recording_name = recording_name
        self.properties = dict(properties or {})
        self.budget_points = budget_points
        self.time_s = 0.0
        self.closed = False
        self.sha256: str | None = None
        self.from_start = True  # the rows begin at the trial's start (a later live window does not)
        self.start: EpisodeStart | None = None
        self.summary: EpisodeSummary | None = None
        # per-step buffers
        self.steps: list[int] = []
        self.metrics: list[tuple[float, ...]] = []
        self.est_pose: list[np.ndarray] = []
        self.true_pose: list[np.ndarray] = []
        self.robot_cov: list[np.ndarray] = []
        self.lm_pos: list[np.ndarray] = []
        self.traj_est = _Thinned(budget_points)
        self.traj_true = _Thinned(budget_points)
        self.lm_ellipses = _Thinned(budget_points)
        self.true_xy: list[np.ndarray] = []
        self.occ: list[tuple[int, bytes]] = []  # the grid as uint8 bytes, logged only when it changes
        self.unc: list[tuple[int, bytes]] = []
        # per-decision buffers
        self.decisions: list[dict[str, Any]] = []
        self._inv_prior = 0.5
        self.log: list[tuple[int, int | None, str, str]] = []

    # -- observer -------------------------------------------------------------------------------
    def on_start(self, start: EpisodeStart) -> None:
        t0 = time.perf_counter()
        self.start = start
        self._inv_prior = 1.0 / (2.0 * start.cfg.map.sigma0 ** 2)
        if start.world_attempt > 0:
            self.log.append((0, None, "WARN", f"world redrawn: attempt {start.world_attempt} (earlier "
                                              "attempts mapped nothing in the initial scan)"))
        self.time_s += time.perf_counter() - t0

    def on_step(self, r: StepRecord) -> None:
        t0 = time.perf_counter()
        s = int(r.step)
        self.steps.append(s)
        m = r.metrics
        self.metrics.append(tuple(float(getattr(m, k)) for k in METRICS))
        self.est_pose.append(np.array(r.poses[-1], dtype=np.float64))
        self.true_pose.append(np.array(r.true_pose, dtype=np.float64))
        self.robot_cov.append(np.array(r.pose_cov[-1][:2, :2], dtype=np.float64))
        self.true_xy.append(np.array(r.true_pose[:2], dtype=np.float32))
        self.lm_pos.append(np.array(r.landmarks, dtype=np.float32).reshape(-1, 2))
        p = r.poses.shape[0]
        self.traj_est.add(s, np.array(r.poses[:, :2], dtype=np.float32), p)
        self.traj_true.add(s, len(self.true_xy), len(self.true_xy))
        n_lm = r.landmarks.shape[0]
        self.lm_ellipses.add(s, (np.array(r.landmarks, dtype=np.float64).reshape(-1, 2),
                                 np.array(r.landmark_cov, dtype=np.float64).reshape(-1, 2, 2)),
                             n_lm * (ELLIPSE_SEGMENTS + 1))
        vm = r.vmap
        occ = (255.5 - 255.0 * vm.prob).astype(np.uint8).tobytes()
        if not self.occ or self.occ[-1][1] != occ:
            self.occ.append((s, occ))
        unc = (0.5 + 255.0 * np.sqrt(np.clip(vm.cov_trace * self._inv_prior, 0.0, 1.0))).astype(np.uint8).tobytes()
        if not self.unc or self.unc[-1][1] != unc:
            self.unc.append((s, unc))
        self.time_s += time.perf_counter() - t0

    def on_decision(self, r: DecisionRecord) -> None:
        t0 = time.perf_counter()
        k = int(r.candidates.shape[0])
        scores = np.array(r.scores, dtype=float)
        robot = self.est_pose[-1][:2] if self.est_pose else np.zeros(2)
        self.decisions.append({
            "decision": int(r.decision), "step": int(r.step), "candidates": np.array(r.candidates, np.float32),
            "scores": scores, "goal": np.array(r.goal, np.float32), "from": np.array(robot, np.float32),
            "time_s": float(r.time_s), "k": k,
            "timings": {str(n): float(v) for n, v in getattr(r, "timings", {}).items()},
        })
        if 0 <= r.choice < k:
            what = f"chose #{r.choice} score {scores[r.choice]:.4g}"
        else:
            what = "chose a frontier cell outside the candidate set"
        self.log.append((int(r.step), int(r.decision), "INFO",
                         f"decision {r.decision} at step {r.step}: {k} candidates, {what}, goal "
                         f"({r.goal[0]:.1f}, {r.goal[1]:.1f}), {len(r.commands)} commands, "
                         f"{1e3 * r.time_s:.2f} ms"))
        if r.extras:
            self.log.append((int(r.step), int(r.decision), "DEBUG",
                             f"decision {r.decision} extras: {extras_json(r.extras)}"))
        self.time_s += time.perf_counter() - t0

    def on_end(self, summary: EpisodeSummary) -> None:
        t0 = time.perf_counter()
        self.summary = summary
        last = self.steps[-1] if self.steps else 0
        if summary.qr_fallback_step >= 0:
            self.log.append((summary.qr_fallback_step, None, "WARN",
                             f"SLAM fallback: iSAM2's Cholesky found the system indeterminate at step "
                             f"{summary.qr_fallback_step}; the step was redone with QR, which the trial kept"))
        self.log.append((last, None, "INFO",
                         f"end: {summary.reason} after {summary.steps} steps, {summary.decisions} decisions, "
                         f"{summary.distance:.1f} m, explored {summary.final.explored:.3f}"))
        self.time_s += time.perf_counter() - t0
        self.close()

    # -- writing ----------------------------------------------------------------------------------
    def close(self, error: str | None = None) -> None:
        """Send everything buffered into memory (``memory_recording``), then write the bytes with
        ``bench.files.atomic_write_bytes``: a full or failing disk raises its OSError (ENOSPC) from
        our own ``write``, where the SDK's file sink could block for ever waiting on its flush
        (docs/design.md, "The run folder"). The file is verified (``verify_rrd``) before it is
        renamed into place. With ``error`` (a trial that raised), the partial recording ends with an
        ERROR log line."""
        if self.closed:
            return
        t0 = time.perf_counter()
        self.closed = True
        if error is not None:
            self.log.append((self.steps[-1] if self.steps else 0, None, "ERROR", f"trial failed: {error}"))
        data = self.encode(error)
        write_recording(self.path, data)
        self.sha256 = hashlib.sha256(data).hexdigest()
        self.time_s += time.perf_counter() - t0

    def encode(self, error: str | None = None) -> bytes:
        """The whole recording as RRD bytes (blueprint, properties, every entity, the footer)."""
        def send(rec: rr.RecordingStream) -> None:
            self.send_header(rec, error)
            self.send_rows(rec)

        return recording_bytes(APPLICATION_ID, self.recording_id, send)

    def send_header(self, rec: rr.RecordingStream, error: str | None = None) -> None:
        """The blueprint, the recording's name and properties and the static entities."""
        lo, hi = self._bounds()
        rec.send_blueprint(blueprint(lo, hi))
        rec.send_recording_name(self.recording_name)
        self._send_properties(rec, error)
        self._send_static(rec)

    def send_rows(self, rec: rr.RecordingStream) -> None:
        """Every buffered step, decision and log line (all of the trial, or one ``window``)."""
        self._send_steps(rec)
        self._send_decisions(rec)
        self._send_log(rec)

    def window(self, mark: tuple[int, ...] | None) -> tuple[Recorder, tuple[int, ...]]:
        """The rows buffered since ``mark`` (None: since the start) as a recorder of their own, and
        the mark of now: the live stream (bench/live.py) sends each window with ``send_rows``, the
        code that writes the file. A window holds every step's metrics, poses and landmark
        estimates and every decision and log line, but the newest row only of what is large (the
        whole-trajectory strips, the landmark ellipses, the two virtual-map images: one per window,
        as the viewer shows the newest anyway), the whole true trajectory its strip indexes, and
        the start pose only in the first window. Cheap (list slices), made in the trial's thread."""
        now = (len(self.steps), len(self.occ), len(self.unc), len(self.decisions), len(self.log))
        i_step, i_occ, i_unc, i_dec, i_log = mark if mark is not None else (0, 0, 0, 0, 0)
        w = Recorder(self.path, recording_id=self.recording_id, recording_name=self.recording_name,
                     properties=self.properties, budget_points=self.budget_points)
        w.start, w.summary, w.from_start = self.start, self.summary, mark is None
        w.steps, w.metrics = self.steps[i_step:], self.metrics[i_step:]
        w.est_pose, w.true_pose = self.est_pose[i_step:], self.true_pose[i_step:]
        w.robot_cov, w.lm_pos = self.robot_cov[i_step:], self.lm_pos[i_step:]
        w.true_xy = self.true_xy[:]
        if w.steps:
            for mine, theirs in ((self.traj_est, w.traj_est), (self.traj_true, w.traj_true),
                                 (self.lm_ellipses, w.lm_ellipses)):
                if mine.last is not None:
                    theirs.add(*mine.last)
        w.occ, w.unc = self.occ[i_occ:][-1:], self.unc[i_unc:][-1:]
        w.decisions, w.log = self.decisions[i_dec:], self.log[i_log:]
        return w, now

    def finish(self) -> str | None:
        """The SHA-256 of the written recording (after the episode ended), or None."""
        return self.sha256

    def _bounds(self) -> tuple[float, float]:
        if self.start is None:
            return (-30.0, 30.0)
        g = self.start.grid
        return (g.min_xy, g.min_xy + g.n * g.resolution)

    def _send_properties(self, rec: rr.RecordingStream, error: str | None) -> None:
        for name, values in self.properties.items():
            flat = flatten(values)
            if flat:
                rec.send_property(name, rr.AnyValues(**flat))
        if self.start is not None:
            st = self.start
            rec.send_property("trial", rr.AnyValues(
                policy=st.policy, map_size=float(st.cfg.world.map_size), trial=int(st.seeds.trial),
                root_seed=int(st.seeds.root), profile=st.cfg.profile, world_attempt=int(st.world_attempt),
                n_landmarks=int(st.world.n_landmarks)))
        if self.summary is not None:
            s = self.summary
            rec.send_property("summary", rr.AnyValues(
                reason=s.reason, steps=int(s.steps), decisions=int(s.decisions), distance=float(s.distance),
                wall_time_s=float(s.wall_time_s), status="done"))
        elif error is not None:
            rec.send_property("summary", rr.AnyValues(status="failed", error=error))

    def _send_static(self, rec: rr.RecordingStream) -> None:
        if self.start is None:
            return
        st = self.start
        half = st.cfg.world.map_size / 2
        square = np.array([[-half, -half], [half, -half], [half, half], [-half, half], [-half, -half]], np.float32)
        rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)  # y up on screen
        rec.log("world/bounds", rr.LineStrips2D([square], colors=[GREY], radii=0.08), static=True)
        lm = np.array(st.world.landmarks, dtype=np.float32)
        rec.log("world/landmarks/true", rr.Points2D(lm, colors=[GREEN], radii=0.35,
                                                    labels=[f"L{i}" for i in range(lm.shape[0])],
                                                    show_labels=False), static=True)
        g = st.grid
        rec.log("world/virtual_map", rr.Transform3D(translation=[g.min_xy, g.min_xy, 0.0],
                                                    scale=[g.resolution, g.resolution, 1.0]), static=True)
        n = g.n
        rec.log("world/virtual_map/occupancy",
                rr.Image.from_fields(format=rr.components.ImageFormat(width=n, height=n, color_model="L",
                                                                      channel_datatype="U8"),
                                     draw_order=-20.0), static=True)
        rec.log("world/virtual_map/uncertainty",
                rr.Image.from_fields(format=rr.components.ImageFormat(width=n, height=n, color_model="RGB",
                                                                      channel_datatype="U8"),
                                     draw_order=-20.0), static=True)
        for path, color, radius in (("world/trajectory/estimate", BLUE, 0.08), ("world/trajectory/true", GREEN, 0.06),
                                    ("world/landmarks/covariance", ORANGE, 0.05),
                                    ("world/robot/covariance", BLUE, 0.05), ("world/plan", RED, 0.04)):
            rec.log(path, rr.LineStrips2D.from_fields(colors=[color], radii=radius), static=True)
        rec.log("world/landmarks/estimate", rr.Points2D.from_fields(colors=[ORANGE], radii=0.25), static=True)
        rec.log("world/robot/estimate", rr.Arrows2D.from_fields(colors=[BLUE], radii=0.12), static=True)
        rec.log("world/robot/true", rr.Arrows2D.from_fields(colors=[GREEN], radii=0.08), static=True)
        rec.log("world/goal", rr.Points2D.from_fields(colors=[RED], radii=0.7), static=True)
        rec.log("world/frontiers", rr.Points2D.from_fields(radii=0.5, show_labels=False), static=True)
        for m in METRICS:
            rec.log(f"metrics/{m}", rr.SeriesLines(names=m), static=True)
        rec.log("decisions/time_s", rr.SeriesPoints(names="decision time (s)", marker_sizes=2.0), static=True)
        rec.log("decisions/n_candidates", rr.SeriesPoints(names="candidates", marker_sizes=2.0), static=True)

    def _send_steps(self, rec: rr.RecordingStream) -> None:
        if not self.steps:
            return
        steps = np.asarray(self.steps, dtype=np.int64)
        idx = [rr.TimeColumn("step", sequence=steps)]
        metrics = np.asarray(self.metrics, dtype=np.float64)
        for j, m in enumerate(METRICS):
            rec.send_columns(f"metrics/{m}", indexes=idx, columns=rr.Scalars.columns(scalars=metrics[:, j]))
        # robot: the start pose at step 0, then one arrow per step
        est = np.asarray(self.est_pose)
        tru = np.asarray(self.true_pose)
        s0 = steps
        if self.start is not None and self.from_start:
            start = np.asarray(self.start.world.start, dtype=np.float64)[None]
            est, tru, s0 = np.concatenate([start, est]), np.concatenate([start, tru]), np.concatenate([[0], steps])
        idx0 = [rr.TimeColumn("step", sequence=s0)]
        for path, poses, length in (("world/robot/estimate", est, 1.2), ("world/robot/true", tru, 0.9)):
            vec = length * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=1)
            rec.send_columns(path, indexes=idx0, columns=rr.Arrows2D.columns(
                origins=poses[:, :2].astype(np.float32), vectors=vec.astype(np.float32)))
        robot_ell = ellipse_strips(est[-len(steps):, :2], np.asarray(self.robot_cov)).astype(np.float32)
        rec.send_columns("world/robot/covariance", indexes=idx,
                         columns=rr.LineStrips2D.columns(strips=strips_array(robot_ell)))
        # landmark estimates (a variable number per step)
        counts = [p.shape[0] for p in self.lm_pos]
        rec.send_columns("world/landmarks/estimate", indexes=idx, columns=rr.Points2D.columns(
            positions=np.concatenate(self.lm_pos)).partition(counts))
        rows = self.lm_ellipses.items()
        if rows:
            means = np.concatenate([r[1][0] for r in rows])
            covs = np.concatenate([r[1][1] for r in rows])
            strips = ellipse_strips(means, covs).astype(np.float32)
            rec.send_columns("world/landmarks/covariance",
                             indexes=[rr.TimeColumn("step", sequence=[r[0] for r in rows])],
                             columns=rr.LineStrips2D.columns(strips=strips_array(strips)).partition(
                                 [r[1][0].shape[0] for r in rows]))
        rows = self.traj_est.items()
        rec.send_columns("world/trajectory/estimate", indexes=[rr.TimeColumn("step", sequence=[r[0] for r in rows])],
                         columns=rr.LineStrips2D.columns(strips=strips_array([r[1] for r in rows])))
        true_xy = np.concatenate([np.asarray(self.start.world.start[:2], np.float32)[None], np.asarray(self.true_xy)]) \
            if self.start is not None else np.asarray(self.true_xy)
        off = 1 if self.start is not None else 0
        rows = self.traj_true.items()
        rec.send_columns("world/trajectory/true", indexes=[rr.TimeColumn("step", sequence=[r[0] for r in rows])],
                         columns=rr.LineStrips2D.columns(strips=strips_array([true_xy[:r[1] + off] for r in rows])))
        n = self.start.grid.n if self.start is not None else int(round(math.sqrt(len(self.occ[0][1]))))
        if self.occ:
            occ = np.frombuffer(b"".join([o for _, o in self.occ]), np.uint8)
            rec.send_columns("world/virtual_map/occupancy",
                             indexes=[rr.TimeColumn("step", sequence=[s for s, _ in self.occ])],
                             columns=rr.Image.columns(buffer=occ.reshape(len(self.occ), n * n)))
        if self.unc:
            rgb = VIRIDIS[np.frombuffer(b"".join([u for _, u in self.unc]), np.uint8).reshape(len(self.unc), n * n)]
            rec.send_columns("world/virtual_map/uncertainty",
                             indexes=[rr.TimeColumn("step", sequence=[s for s, _ in self.unc])],
                             columns=rr.Image.columns(buffer=rgb.reshape(len(self.unc), -1)))

    def _send_decisions(self, rec: rr.RecordingStream) -> None:
        if not self.decisions:
            return
        d = self.decisions
        idx = [rr.TimeColumn("step", sequence=[x["step"] for x in d]),
               rr.TimeColumn("decision", sequence=[x["decision"] for x in d])]
        rec.send_columns("decisions/time_s", indexes=idx,
                         columns=rr.Scalars.columns(scalars=np.array([x["time_s"] for x in d])))
        rec.send_columns("decisions/n_candidates", indexes=idx,
                         columns=rr.Scalars.columns(scalars=np.array([x["k"] for x in d], dtype=float)))
        for part in sorted({n for x in d for n in x["timings"]}):
            have = [x for x in d if part in x["timings"]]
            rec.send_columns(f"decisions/timing/{part}",
                             indexes=[rr.TimeColumn("step", sequence=[x["step"] for x in have]),
                                      rr.TimeColumn("decision", sequence=[x["decision"] for x in have])],
                             columns=rr.Scalars.columns(scalars=np.array([x["timings"][part] for x in have])))
        ks = [x["k"] for x in d]
        cands = np.concatenate([x["candidates"].reshape(-1, 2) for x in d])
        scores = np.concatenate([x["scores"] for x in d])
        colors = score_colors(scores, np.repeat(np.arange(len(d)), ks))
        labels = [f"{v:.4g}" for v in scores.tolist()]
        rec.send_columns("world/frontiers", indexes=idx, columns=rr.Points2D.columns(
            positions=cands, colors=colors, labels=labels).partition(ks))
        rec.send_columns("world/goal", indexes=idx,
                         columns=rr.Points2D.columns(positions=np.stack([x["goal"] for x in d])))
        plans = np.stack([np.stack([x["from"], x["goal"]]) for x in d])
        rec.send_columns("world/plan", indexes=idx, columns=rr.LineStrips2D.columns(strips=strips_array(plans)))

    def _send_log(self, rec: rr.RecordingStream) -> None:
        if not self.log:
            return
        rec.send_columns("log", indexes=[rr.TimeColumn("step", sequence=[e[0] for e in self.log])],
                         columns=rr.TextLog.columns(text=[e[3] for e in self.log], level=[e[2] for e in self.log]))
