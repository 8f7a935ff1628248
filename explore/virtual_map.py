"""The virtual map: occupancy probabilities and virtual-landmark covariances (docs/algorithm.md §3).

Both follow from the current SLAM estimate and marginals at every step. The views of a cell are
fused in trajectory order, so when every pose of the previous map's trajectory kept its estimate and
marginal bit for bit (a step in which iSAM2 moved no old estimate and no re-observation touched the
old marginals: about two steps in three of a long 100 m trial), ``build_virtual_map(...,
previous=map)`` continues the fusion from that map's state with the new poses alone; that is the
same sequence of floating-point operations as the rebuild from scratch, so the result is bit for bit
the same (tests/explore/test_virtual_map.py checks it step by step). Any other step is rebuilt.

A trial's maps are lazy (``build_virtual_map(..., lazy=True)``, what ``TrialState.step`` builds):
the views and occupancy are counted at every step (on from the previous map's where the estimates
are a prefix: views do not depend on the marginals), and the E-step only when a map's information
or tr(Sigma_v) is first read (a decision, a recording), continuing the latest fusion an earlier map
computed. ``Episode.decision_state`` completes the map before the policy's timer starts, so a trial
without a recording runs one E-step per decision instead of one per step. The numbers are the eager
map's, bit for bit (the tests read them now and then, as decisions do, against the rebuild).

Occupancy (§3.2). The lab code applies, per pose in trajectory order and per cell in the sensor
footprint, an occupied hit when the cell's log-odds is positive and a free hit otherwise, clamping
after each hit. A cell starts positive only if an estimated landmark lies in it, and hits never
change the sign, so the result has a closed form that we use: with n landmark estimates in the cell
and k views of it,

    l = min((n + k) * hit, l_max)   if n > 0,        l = max(-k * hit, l_min)   otherwise.

E-step (§3.3). Each view of a cell from pose x_i predicts the information
Lambda = H_l^T (R + H_x Sigma_xi H_x^T)^-1 H_l; the views are fused in trajectory order by
determinant-maximising covariance intersection. The loop is compiled with numba.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numba
import numpy as np

from explore.config import Config
from explore.geometry import Grid

#: The kernel's grid and sensor arguments: n, min_xy, res, stencil, max_range, min_range, bearing_limit,
#: var_b, var_r (``build_virtual_map``).
_Consts = tuple[int, float, float, np.ndarray, float, float, float, float, float]


@dataclass(frozen=True)
class _Fusion:
    """What a later map needs to continue the fusion from this one: the poses and marginals the map
    was built from (arrays that are replaced, never mutated), its views and fused information, the
    cells updated by at least one view, and the scalar arguments of the kernel (continuing needs the
    same ones)."""

    poses: np.ndarray
    pose_cov: np.ndarray
    views: np.ndarray
    info: np.ndarray
    updated: np.ndarray
    args: tuple


class _EStep:
    """The E-step of one map, computed when first read (``build_virtual_map(lazy=True)``): the
    arguments it needs, the latest fusion known when the map was built (to continue from), and,
    once computed, the information and tr(Sigma_v) per cell and the map's own fusion."""

    __slots__ = ("args", "basis", "info", "cov_trace", "fusion")

    def __init__(self, args: tuple[Config, np.ndarray, _Consts, float] | None, basis: _Fusion | None,
                 info: np.ndarray | None = None, fusion: _Fusion | None = None) -> None:
        self.args, self.basis, self.fusion = args, basis, fusion
        self.info = info
        self.cov_trace = None if info is None else _cov_trace(info)


@dataclass(frozen=True)
class VirtualMap:
    """prob (C,) occupancy probability per cell (row-major, C = n*n); info (C, 2, 2) virtual
    landmark information; cov_trace (C,) tr(Sigma_v); explored fraction of inner cells. A map built
    with ``lazy=True`` computes info and cov_trace (the E-step) when one of them is first read; the
    numbers are the same either way."""

    grid: Grid
    prob: np.ndarray
    views: np.ndarray
    explored: float
    poses: np.ndarray = field(repr=False, compare=False)
    views_key: tuple = field(repr=False, compare=False)
    _estep: _EStep = field(repr=False, compare=False)

    @property
    def info(self) -> np.ndarray:
        info = self.complete()._estep.info
        assert info is not None
        return info

    @property
    def cov_trace(self) -> np.ndarray:
        cov_trace = self.complete()._estep.cov_trace
        assert cov_trace is not None
        return cov_trace

    @property
    def fusion(self) -> _Fusion | None:
        """The latest fusion this map can be continued from: its own once its E-step is computed,
        else the one it would have continued from."""
        e = self._estep
        return e.fusion if e.info is not None else e.basis

    @property
    def estep_computed(self) -> bool:
        return self._estep.info is not None

    def complete(self) -> VirtualMap:
        """This map with its E-step computed (a lazy map computes it now; see ``build_virtual_map``)."""
        if self._estep.info is None:
            _compute_estep(self)
        return self

    def cov(self) -> np.ndarray:
        """Virtual-landmark covariances (C, 2, 2)."""
        return np.linalg.inv(self.info)


@numba.njit(cache=True, inline="always")
def _ci_weight(a11, a12, a22, b11, b12, b22):  # pragma: no cover - compiled
    """w in [0, 1] maximising det(w A + (1 - w) B) for 2x2 SPD information matrices A, B."""
    det_a = a11 * a22 - a12 * a12
    det_b = b11 * b22 - b12 * b12
    # c = det(A) tr(A^-1 B) = a22 b11 - 2 a12 b12 + a11 b22
    c = a22 * b11 - 2.0 * a12 * b12 + a11 * b22
    d = det_a + det_b - c
    # f(w) = d w^2 + (c - 2 det_b) w + det_b; f(0) = det_b, f(1) = det_a
    best_w = 1.0 if det_a >= det_b else 0.0
    best_f = max(det_a, det_b)
    if d < -1e-300:
        ws = (2.0 * det_b - c) / (2.0 * d)
        if 0.0 < ws < 1.0:
            fs = d * ws * ws + (c - 2.0 * det_b) * ws + det_b
            if fs > best_f:
                best_w = ws
    return best_w


def ci_weight(a: np.ndarray, b: np.ndarray) -> float:
    """The covariance-intersection weight of information A (2, 2) against B (2, 2)."""
    return float(_ci_weight(a[0, 0], a[0, 1], a[1, 1], b[0, 0], b[0, 1], b[1, 1]))


@numba.njit(cache=True)
def _rebuild(poses, pose_cov, n, min_xy, res, stencil, max_range, min_range, bearing_limit,
             var_b, var_r, info0, skip_cells, replace_prior, with_info):  # pragma: no cover - compiled
    """Views per cell (occupancy footprint) and the fused information per cell (E-step).

    poses (P, 3), pose_cov (P, 3, 3), stencil (S, 2) of (di, dj); skip_cells (C,) bool cells the
    E-step leaves alone; ``with_info`` False: the views only (info stays the prior). Returns views
    (C,) int64, info (C, 2, 2) and updated (C,) bool."""
    C = n * n
    views = np.zeros(C, dtype=np.int64)
    info = np.empty((C, 2, 2))
    for c in range(C):
        info[c, 0, 0] = info0
        info[c, 0, 1] = 0.0
        info[c, 1, 0] = 0.0
        info[c, 1, 1] = info0
    updated = np.zeros(C, dtype=np.bool_)
    _fuse(poses, pose_cov, 0, n, min_xy, res, stencil, max_range, min_range, bearing_limit, var_b, var_r,
          skip_cells, replace_prior, views, info, updated, with_info)
    return views, info, updated


@numba.njit(cache=True)
def _fuse(poses, pose_cov, start, n, min_xy, res, stencil, max_range, min_range, bearing_limit,
          var_b, var_r, skip_cells, replace_prior, views, info, updated, with_info):  # pragma: no cover - compiled
    """In place: the views of poses[start:] added to views, info and updated, in trajectory order
    (``with_info`` False: to views only)."""
    wide = bearing_limit > 1.5707963267948966 + 1e-9  # pi/2 and a margin above its rounding
    # behind the sensor (qx <= 0) with a wide limit, |atan2(qy, qx)| < limit iff |qy| / |qx| exceeds
    # tan(pi - limit); above this bound (0.1 % and 1e-12 of slack over it) the test cannot fail
    behind = math.tan(math.pi - bearing_limit) * 1.001 + 1e-12 if wide else 0.0
    for p in range(start, poses.shape[0]):
        px, py, th = poses[p, 0], poses[p, 1], poses[p, 2]
        ct, st = math.cos(th), math.sin(th)
        S = pose_cov[p]
        # skip degenerate pose marginals: det(Sigma^-1) < 1e-10  <=>  det(Sigma) > 1e10
        det_s = (S[0, 0] * (S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1])
                 - S[0, 1] * (S[1, 0] * S[2, 2] - S[1, 2] * S[2, 0])
                 + S[0, 2] * (S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]))
        use_pose = det_s < 1e10
        ci = int(math.floor((py - min_xy) / res))
        cj = int(math.floor((px - min_xy) / res))
        for s in range(stencil.shape[0]):
            i = ci + stencil[s, 0]
            j = cj + stencil[s, 1]
            if i < 0 or j < 0 or i >= n or j >= n:
                continue
            vx = min_xy + (j + 0.5) * res
            vy = min_xy + (i + 0.5) * res
            dx, dy = vx - px, vy - py
            r = math.sqrt(dx * dx + dy * dy)
            if r >= max_range:
                continue
            qx = ct * dx + st * dy
            qy = -st * dx + ct * dy
            # where qx > 0 the bearing atan2(qy, qx) lies in (-pi/2, pi/2], inside a limit wider
            # than pi/2, so the test (and the atan2) is needed only behind the sensor, and there
            # only in the wedge |qy| <= behind * |qx| around the limit
            if not wide or (qx <= 0.0 and abs(qy) <= -behind * qx):
                b = math.atan2(qy, qx)
                if not (-bearing_limit < b < bearing_limit):
                    continue
            c = i * n + j
            views[c] += 1
            if not with_info or r <= min_range or not use_pose or skip_cells[c]:
                continue
            r2 = r * r
            # H_x (2x3) and H_l (2x2), gtsam right-perturbation on the pose
            hx00, hx01, hx02 = qy / r2, -qx / r2, -1.0
            hx10, hx11 = -qx / r, -qy / r
            g0, g1 = -qy / r2, qx / r2
            hl00 = g0 * ct - g1 * st
            hl01 = g0 * st + g1 * ct
            hl10, hl11 = dx / r, dy / r
            # M = R + H_x S H_x^T (H_x[1, 2] = 0: the range does not depend on the heading)
            t00 = hx00 * S[0, 0] + hx01 * S[1, 0] + hx02 * S[2, 0]
            t01 = hx00 * S[0, 1] + hx01 * S[1, 1] + hx02 * S[2, 1]
            t02 = hx00 * S[0, 2] + hx01 * S[1, 2] + hx02 * S[2, 2]
            t10 = hx10 * S[0, 0] + hx11 * S[1, 0]
            t11 = hx10 * S[0, 1] + hx11 * S[1, 1]
            m00 = var_b + t00 * hx00 + t01 * hx01 + t02 * hx02
            m01 = t00 * hx10 + t01 * hx11
            m11 = var_r + t10 * hx10 + t11 * hx11
            detm = m00 * m11 - m01 * m01
            i00, i01, i11 = m11 / detm, -m01 / detm, m00 / detm
            # Lambda_pred = H_l^T M^-1 H_l
            u00 = i00 * hl00 + i01 * hl10
            u01 = i00 * hl01 + i01 * hl11
            u10 = i01 * hl00 + i11 * hl10
            u11 = i01 * hl01 + i11 * hl11
            l00 = hl00 * u00 + hl10 * u10
            l01 = hl00 * u01 + hl10 * u11
            l11 = hl01 * u01 + hl11 * u11
            if not updated[c] and replace_prior:
                info[c, 0, 0] = l00
                info[c, 0, 1] = l01
                info[c, 1, 0] = l01
                info[c, 1, 1] = l11
                updated[c] = True
                continue
            updated[c] = True
            a00, a01, a11 = info[c, 0, 0], info[c, 0, 1], info[c, 1, 1]
            w = _ci_weight(a00, a01, a11, l00, l01, l11)
            info[c, 0, 0] = w * a00 + (1.0 - w) * l00
            v01 = w * a01 + (1.0 - w) * l01
            info[c, 0, 1] = v01
            info[c, 1, 0] = v01
            info[c, 1, 1] = w * a11 + (1.0 - w) * l11


def occupancy_logodds(cfg: Config, grid: Grid, landmarks: np.ndarray, views: np.ndarray) -> np.ndarray:
    """Closed-form log-odds (C,) from the landmark estimates (M, 2) and the views per cell (C,)."""
    m = cfg.map
    n_lm = np.zeros(grid.size, dtype=np.int64)
    if landmarks.shape[0]:
        inside = grid.inside(landmarks)
        np.add.at(n_lm, grid.cell_of(landmarks[inside]), 1)
    occ = np.minimum((n_lm + views) * m.logodds_hit, m.logodds_max)
    free = np.maximum(-views * m.logodds_hit, m.logodds_min)
    return np.where(n_lm > 0, occ, free)


def explored_fraction(cfg: Config, grid: Grid, prob: np.ndarray) -> float:
    m = cfg.map
    done = (prob < m.explored_low) | (prob > m.explored_high)
    return float(np.count_nonzero(done & grid.inner_mask) / grid.n_inner)


def build_virtual_map(cfg: Config, grid: Grid, poses: np.ndarray, pose_cov: np.ndarray,
                      landmarks: np.ndarray, previous: VirtualMap | None = None, lazy: bool = False) -> VirtualMap:
    """Rebuild occupancy and virtual landmarks from poses (P, 3), their marginals (P, 3, 3) and the
    landmark estimates (M, 2). ``previous``: the map of an earlier step of the same trajectory; where
    its poses and marginals are a bit-for-bit prefix of these, its fusion is continued with the new
    poses (module doc), the same result as without it. ``lazy``: the views (occupancy) now, counted
    on from ``previous`` where its poses are a prefix of these, and the E-step when info or cov_trace
    is first read (continuing the latest fusion ``previous`` knows), the same numbers as eager."""
    s, m = cfg.sensor, cfg.map
    stencil = _stencil(grid, s.max_range)
    poses = np.ascontiguousarray(poses, dtype=float)
    pose_cov = np.ascontiguousarray(pose_cov, dtype=float)
    consts = (grid.n, grid.min_xy, grid.resolution, stencil, s.max_range, s.min_range, s.bearing_limit,
              s.sigma_bearing ** 2, s.sigma_range ** 2)
    info0 = 1.0 / m.sigma0 ** 2
    no_skip = np.zeros(grid.size, dtype=np.bool_)
    vkey = (grid, s.max_range, s.min_range, s.bearing_limit)
    if lazy:
        views = _views(poses, pose_cov, consts, info0, no_skip, m.first_view_replaces_prior, vkey, previous)
        prob = _probability(cfg, grid, landmarks, views)
        basis = previous.fusion if previous is not None else None
        return VirtualMap(grid, prob, views, explored_fraction(cfg, grid, prob), poses, vkey,
                          _EStep((cfg, pose_cov, consts, info0), basis))
    if m.estep_skip_free:  # the skipped cells depend on the final occupancy: two full passes
        views, info, _ = _rebuild(poses, pose_cov, *consts, info0, no_skip, m.first_view_replaces_prior, True)
        prob = _probability(cfg, grid, landmarks, views)
        views, info, _ = _rebuild(poses, pose_cov, *consts, info0, prob < m.explored_low,
                                  m.first_view_replaces_prior, True)
        return VirtualMap(grid, prob, views, explored_fraction(cfg, grid, prob), poses, vkey,
                          _EStep(None, None, info))
    views, info, fusion = _fused(poses, pose_cov, consts, info0, no_skip, m.first_view_replaces_prior, grid,
                                 previous.fusion if previous is not None else None, None)
    prob = _probability(cfg, grid, landmarks, views)
    return VirtualMap(grid, prob, views, explored_fraction(cfg, grid, prob), poses, vkey,
                      _EStep(None, None, info, fusion))


def _fused(poses: np.ndarray, pose_cov: np.ndarray, consts: _Consts, info0: float, no_skip: np.ndarray,
           replace_prior: bool, grid: Grid, basis: _Fusion | None,
           views_known: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, _Fusion]:
    """Views, information and the fusion of poses/pose_cov: continued from ``basis`` where it is
    continuable (``_continuable``), else rebuilt. ``views_known``: the views of these poses when
    already counted (the lazy path), which the result then shares."""
    key = consts[:3] + consts[4:] + (info0, replace_prior)
    start = _continuable(basis, grid, key, poses, pose_cov)
    if start:
        assert basis is not None
        views, info, updated = basis.views.copy(), basis.info.copy(), basis.updated.copy()
        _fuse(poses, pose_cov, start, *consts, no_skip, replace_prior, views, info, updated, True)
    else:
        views, info, updated = _rebuild(poses, pose_cov, *consts, info0, no_skip, replace_prior, True)
    if views_known is not None:
        views = views_known
    return views, info, _Fusion(poses, pose_cov, views, info, updated, key + (grid,))


def _views(poses: np.ndarray, pose_cov: np.ndarray, consts: _Consts, info0: float, no_skip: np.ndarray,
           replace_prior: bool, vkey: tuple, previous: VirtualMap | None) -> np.ndarray:
    """The views per cell alone (the lazy path): counted on from ``previous``'s where its poses are
    a bit-for-bit prefix of these and its grid and sensor the same (views depend on the estimates
    only), else counted afresh."""
    k = previous.poses.shape[0] if previous is not None and previous.views_key == vkey else 0
    if previous is not None and k and k <= poses.shape[0] and np.array_equal(previous.poses, poses[:k]):
        views = previous.views.copy()
        info, updated = np.empty((0, 2, 2)), np.empty(0, dtype=np.bool_)
        _fuse(poses, pose_cov, k, *consts, no_skip, replace_prior, views, info, updated, False)
        return views
    views, _, _ = _rebuild(poses, pose_cov, *consts, info0, no_skip, replace_prior, False)
    return views


def _compute_estep(vm: VirtualMap) -> None:
    e = vm._estep
    assert e.args is not None
    cfg, pose_cov, consts, info0 = e.args
    m = cfg.map
    if m.estep_skip_free:
        _, info, _ = _rebuild(vm.poses, pose_cov, *consts, info0, vm.prob < m.explored_low,
                              m.first_view_replaces_prior, True)
        fusion = None
    else:
        _, info, fusion = _fused(vm.poses, pose_cov, consts, info0, np.zeros(vm.grid.size, dtype=np.bool_),
                                 m.first_view_replaces_prior, vm.grid, e.basis, vm.views)
    e.info, e.cov_trace, e.fusion, e.args, e.basis = info, _cov_trace(info), fusion, None, None


def _cov_trace(info: np.ndarray) -> np.ndarray:
    det = info[:, 0, 0] * info[:, 1, 1] - info[:, 0, 1] ** 2
    return (info[:, 0, 0] + info[:, 1, 1]) / det


def _probability(cfg: Config, grid: Grid, landmarks: np.ndarray, views: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-occupancy_logodds(cfg, grid, landmarks, views)))


def _continuable(basis: _Fusion | None, grid: Grid, key: tuple, poses: np.ndarray, pose_cov: np.ndarray) -> int:
    """The number of poses of the fusion ``basis`` to continue from (0: rebuild): all of them, where
    its poses and marginals are bit for bit the first ones of these and it was built with the same
    kernel arguments on the same grid."""
    if basis is None or basis.args != key + (grid,):
        return 0
    k = basis.poses.shape[0]
    if k == 0 or k > poses.shape[0]:
        return 0
    if not (np.array_equal(basis.poses, poses[:k]) and np.array_equal(basis.pose_cov, pose_cov[:k])):
        return 0
    return k


@functools.lru_cache(maxsize=16)
def _stencil(grid: Grid, radius: float) -> np.ndarray:
    return np.ascontiguousarray(grid.stencil(radius), dtype=np.int64)
