"""The EM planner (docs/algorithm.md §4, §9): reward of every candidate by forward simulation.

r_a = U_0 - U_a - alpha_a D_a, with U the sum of tr(Sigma_v) over the cells that count (inner cells
in ``paper``, all cells in ``lab``), alpha_a = alpha_start - (alpha_start - alpha_end) f_known of the
predicted map, and D_a the path cost of the straight-line plan.

Modes (``cfg.em.mode``):

* ``belief`` (paper): the planned poses are noise-free compositions from the current estimate;
  predicted noise-free measurements of the mapped landmarks within range; no new landmarks. Only
  covariances change.
* ``oracle`` (lab code, quirk Q4): a copy of the true simulator (its landmarks, seen or not, and
  copies of its noise streams, so every candidate sees the same random numbers) drives a copy of
  iSAM2 along the plan.

Belief mode has two implementations that must agree (tests, and ``bench.tools.em_check`` on many states):

* ``exact``: copy iSAM2 (``gtsam.ISAM2(isam)``), add the predicted factors step by step, update,
  recover every marginal with ``gtsam.Marginals``, rebuild the whole virtual map. The marginals are
  taken at the belief-mode estimate (current estimate + planned poses); optionally at iSAM2's
  relinearised estimate, to measure that effect.
* ``fast`` (default): the predicted factors touch only S = {x_last} + the landmarks they observe,
  and the new poses. Marginalising the new poses out is a low-rank update through S. With the
  current joint covariance columns G = Cov(all poses, S) and Sigma_SS (one banded solve per
  decision, from the step's own factorisation), each candidate solves a small dense system over
  S + the new poses, and every old pose's marginal moves by
  K_p (Sigma'_SS - Sigma_SS) K_p^T, K_p = G_p Sigma_SS^-1 (exact for the linearised system).
  The new factors are linearised where the marginals are (docs/metrics.md): at iSAM2's
  linearisation point of x_last and the landmarks, and at the noise-free poses predicted from
  there, where the odometry residuals are zero. Which landmarks are in range, and where the
  predicted map's poses lie, comes from the current estimate.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from explore.config import Config, override
from explore.geometry import Grid, wrap
from explore.planner import path_cost, plan
from explore.policies import Decision, DecisionState
from explore.robot import Measurements, Simulator
from explore.slam import bearing_range_jacobians_whitened, exact_marginals
from explore.virtual_map import VirtualMap, build_virtual_map


@dataclass(frozen=True)
class Rewards:
    """Per candidate (K,): raw reward r_a, normalised reward (docs/algorithm.md §4.6), U_a, alpha_a,
    path cost D_a; u0 the utility of the current map."""

    raw: np.ndarray
    normalised: np.ndarray
    utility: np.ndarray
    alpha: np.ndarray
    cost: np.ndarray
    u0: float


def counted_cells(cfg: Config, grid: Grid) -> np.ndarray:
    """Cells that enter U and f_known: inner cells (paper, [P] §3.2) or every cell (lab, Q3)."""
    return grid.inner_mask if cfg.em.reward_cells == "inner" else np.ones(grid.size, dtype=bool)


def utility(cfg: Config, vmap: VirtualMap) -> tuple[float, float]:
    """(U, alpha) of a virtual map: U = sum tr(Sigma_v) over counted cells; alpha from f_known, the
    fraction of counted cells with p < known_below."""
    mask = counted_cells(cfg, vmap.grid)
    u = float(vmap.cov_trace[mask].sum())
    f_known = float(np.count_nonzero(vmap.prob[mask] < cfg.em.known_below) / np.count_nonzero(mask))
    e = cfg.em
    return u, e.alpha_start - (e.alpha_start - e.alpha_end) * f_known


def normalise(raw: np.ndarray) -> np.ndarray:
    """Min-max normalisation to [0, 1]; one candidate or all equal gives 1 (quirk Q25)."""
    raw = np.asarray(raw, dtype=float)
    lo, hi = raw.min(), raw.max()
    if not hi - lo > 1e-12 * max(1.0, abs(hi)):
        return np.ones_like(raw)
    return (raw - lo) / (hi - lo)


def labels(cfg: Config, raw: np.ndarray) -> np.ndarray:
    """Eq. (7): 1 where the normalised reward exceeds the threshold."""
    return (normalise(raw) > cfg.em.label_threshold).astype(np.int8)


def predict_poses(pose: np.ndarray, commands: np.ndarray) -> np.ndarray:
    """Noise-free poses (K, 3) after each command (K, 3) from pose (3,): ``geometry.compose`` applied
    K times, bit for bit (tests), with the headings first (they do not depend on x, y), the cosines
    and sines of all of them in one call, and the positions accumulated in the same order."""
    n = commands.shape[0]
    out = np.empty((n, 3))
    if n == 0:
        return out
    x, y, t = (float(v) for v in np.asarray(pose, dtype=float))
    dx, dy, dt = (commands[:, i].tolist() for i in range(3))
    before = np.empty(n)  # the heading each command starts from
    for k in range(n):
        before[k] = t
        t = float(wrap(t + dt[k]))
        out[k, 2] = t
    c, s = np.cos(before).tolist(), np.sin(before).tolist()
    for k in range(n):
        x, y = x + c[k] * dx[k] - s[k] * dy[k], y + s[k] * dx[k] + c[k] * dy[k]
        out[k, 0], out[k, 1] = x, y
    return out


def predicted_measurements(cfg: Config, poses: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, ...]:
    """Noise-free measurements from poses (K, 3) of the landmark estimates (M, 2) that the sensor
    would keep. Returns (pose index, landmark index, bearing, range), each (n,)."""
    s = cfg.sensor
    if landmarks.shape[0] == 0 or poses.shape[0] == 0:
        e = np.empty(0, dtype=np.int64)
        return e, e, np.empty(0), np.empty(0)
    d = landmarks[None, :, :] - poses[:, None, :2]
    r = np.hypot(d[..., 0], d[..., 1])
    b = (np.arctan2(d[..., 1], d[..., 0]) - poses[:, None, 2] + np.pi) % (2 * np.pi) - np.pi
    ok = (r > s.min_range) & (r < s.max_range) & (np.abs(b) < s.bearing_limit)
    k, j = np.nonzero(ok)
    return k, j, b[k, j], r[k, j]


def between_jacobian_prev(u: np.ndarray) -> np.ndarray:
    """d error / d x_prev of a Pose2 BetweenFactor at zero residual: -Ad(u^-1) (gtsam convention;
    the Jacobian on x_next is the identity). u (3,) gives (3, 3); u (K, 3) gives (K, 3, 3)."""
    u = np.asarray(u, dtype=float)
    dx, dy, dt = u[..., 0], u[..., 1], u[..., 2]
    c, s = np.cos(dt), np.sin(dt)
    out = np.full(u.shape[:-1] + (3, 3), -0.0)  # the negated matrix's zeros are -0.0
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = -c, -s, -(s * dx - c * dy)
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = s, -c, -(c * dx + s * dy)
    out[..., 2, 2] = -1.0
    return out


def bearing_range_jacobians(pose: np.ndarray, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H_x (2, 3) (right perturbation of the pose) and H_l (2, 2) of (bearing, range), unwhitened
    (``explore.slam.bearing_range_jacobians_whitened`` with unit weights)."""
    hx, hl = bearing_range_jacobians_whitened(np.asarray(pose, dtype=float)[None], np.asarray(point, dtype=float)[None],
                                              np.ones(2))
    return hx[0], hl[0]


def linearization_pose_and_landmarks(slam) -> tuple[np.ndarray, np.ndarray]:
    """iSAM2's linearisation point of the last pose (3,) and of the landmarks (M, 2), id order."""
    lp = slam.linearization_point()
    last = lp.atPose2(X(slam.n_poses - 1))
    return (np.array([last.x(), last.y(), last.theta()]),
            gtsam.utilities.extractPoint2(lp).reshape(-1, 2))


class _BeliefContext:
    """Per-decision quantities shared by every candidate of the fast belief path."""

    def __init__(self, state: DecisionState) -> None:
        self.cfg, self.grid, self.slam = state.cfg, state.grid, state.slam
        self.pose_cov = state.marginals.pose_cov
        self.G, self.sss = state.marginals.last_pose_and_landmark_columns()
        self.lin_pose, self.lin_landmarks = linearization_pose_and_landmarks(self.slam)
        m, s = self.cfg.motion, self.cfg.sensor
        self.w_odom = 1.0 / np.array([m.sigma_xy, m.sigma_xy, m.sigma_theta])
        self.w_meas = 1.0 / np.array([s.sigma_bearing, s.sigma_range])

    def jacobian(self, commands: np.ndarray, new_lin: np.ndarray, kk: np.ndarray, jj: np.ndarray,
                 touched: np.ndarray) -> np.ndarray:
        """The whitened Jacobian of a candidate's predicted factors: rows the K odometry factors
        (3 each), then the measurements (2 each, in ``predicted_measurements`` order); columns S =
        x_last and the touched landmarks (3 + 2 per landmark, ``touched`` order), then the K new
        poses. ``new_lin``: the new poses predicted from the linearisation point."""
        n_s, n_k = 3 + 2 * touched.size, commands.shape[0]
        J = np.zeros((3 * n_k + 2 * kk.size, n_s + 3 * n_k))
        three, two = np.arange(3), np.arange(2)
        rows = 3 * np.arange(n_k)[:, None] + three  # (K, 3)
        prev = np.concatenate([[0], n_s + 3 * np.arange(n_k - 1)])[:, None] + three
        J[rows[:, :, None], prev[:, None, :]] = between_jacobian_prev(commands) * self.w_odom[:, None]
        J[rows, n_s + rows] = self.w_odom
        if kk.size:
            hx, hl = bearing_range_jacobians_whitened(new_lin[kk], self.lin_landmarks[jj], self.w_meas)
            mrows = 3 * n_k + 2 * np.arange(kk.size)[:, None] + two  # (n, 2)
            J[mrows[:, :, None], (n_s + 3 * kk)[:, None, None] + three] = hx
            lcols = (3 + 2 * np.searchsorted(touched, jj))[:, None, None] + two
            J[mrows[:, :, None], lcols] = hl
        return J

    def predicted_map(self, commands: np.ndarray) -> VirtualMap:
        cfg, slam = self.cfg, self.slam
        new = predict_poses(slam.pose, commands)
        new_lin = predict_poses(self.lin_pose, commands)
        kk, jj, _, _ = predicted_measurements(cfg, new, slam.landmarks)
        touched = np.unique(jj)
        s_cols = np.concatenate([[0, 1, 2], np.stack([3 + 2 * touched, 4 + 2 * touched], 1).ravel()]).astype(int)
        n_s, n_k = s_cols.size, new.shape[0]
        J = self.jacobian(commands, new_lin, kk, jj, touched)
        sigma_ss = self.sss[np.ix_(s_cols, s_cols)]
        prior = np.linalg.inv(sigma_ss)
        info = J.T @ J
        info[:n_s, :n_s] += prior
        joint = np.linalg.inv(info)
        diag = n_s + 3 * np.arange(n_k)[:, None] + np.arange(3)  # (K, 3)
        new_cov = joint[diag[:, :, None], diag[:, None, :]]
        gain = self.G[:, s_cols] @ prior
        delta = joint[:n_s, :n_s] - sigma_ss
        gd = (gain @ delta).reshape(-1, 3, n_s)
        upd = gd @ gain.reshape(-1, 3, n_s).transpose(0, 2, 1)
        poses = np.concatenate([slam.poses, new])
        covs = np.concatenate([self.pose_cov + upd, new_cov])
        return build_virtual_map(cfg, self.grid, poses, covs, slam.landmarks)


def _belief_map_exact(state: DecisionState, commands: np.ndarray, relinearise: bool = False) -> VirtualMap:
    """The reference: copy iSAM2, add the predicted factors one step at a time, update, recover every
    marginal with ``gtsam.Marginals``, rebuild the whole virtual map.

    Belief mode asserts that the estimate does not move (the new residuals are zero), so by default
    the marginals are taken at iSAM2's linearisation point plus the planned poses predicted from
    it, where the step's marginals are. ``relinearise=True`` takes them at the linearisation point
    of the iSAM2 copy after its updates instead (iSAM2 may relinearise, and new poses start from the
    estimate); that variant measures how much the linearisation point matters, it is not what the
    fast path computes."""
    cfg, base = state.cfg, state.slam
    slam = base.copy()
    new = predict_poses(base.pose, commands)
    kk, jj, b, r = predicted_measurements(cfg, new, base.landmarks)
    ids = base.landmark_ids
    for k, u in enumerate(commands):
        sel = kk == k
        slam.step(u, Measurements(ids[jj[sel]], b[sel], r[sel]))
    if relinearise:
        marg = slam.exact_marginals()
        return build_virtual_map(cfg, state.grid, slam.poses, marg.pose_cov, slam.landmarks)
    values = gtsam.Values(base.linearization_point())
    lin_pose, _ = linearization_pose_and_landmarks(base)
    for k, p in enumerate(predict_poses(lin_pose, commands)):
        values.insert(X(base.n_poses + k), gtsam.Pose2(*p))
    marg = exact_marginals(slam.graph(), values, ids, base.n_poses + len(new))
    poses = np.concatenate([base.poses, new])
    return build_virtual_map(cfg, state.grid, poses, marg.pose_cov, base.landmarks)


def copy_simulator(sim: Simulator) -> Simulator:
    """The true simulator with copies of its noise streams (common random numbers)."""
    new = Simulator(sim.cfg, sim.world, copy.deepcopy(sim.motion_rng), copy.deepcopy(sim.sensor_rng))
    new.pose = sim.pose.copy()
    return new


def _oracle_map(state: DecisionState, commands: np.ndarray, exact: bool) -> VirtualMap:
    if state.simulator is None:
        raise ValueError("EM in oracle mode reads the true simulator, and this decision state has none (the "
                         "policy must set uses_simulator = True)")
    sim, slam = copy_simulator(state.simulator), state.slam.copy()
    for u in commands:
        sim.move(u)
        slam.step(u, sim.sense())
    marg = slam.exact_marginals() if exact else slam.marginals()
    return build_virtual_map(state.cfg, state.grid, slam.poses, marg.pose_cov, slam.landmarks)


def em_rewards(state: DecisionState, exact: bool = False, mode: str | None = None,
               relinearise: bool = False) -> Rewards:
    """The reward of every candidate of the decision state (see the module doc). ``exact`` uses the
    slow reference; ``relinearise`` (belief mode, exact only) takes its marginals at iSAM2's
    updated estimate."""
    cfg = state.cfg
    mode = mode or cfg.em.mode
    u0, _ = utility(cfg, state.vmap)
    ctx = _BeliefContext(state) if (mode == "belief" and not exact) else None
    n = len(state.candidates)
    util, alpha, cost = np.empty(n), np.empty(n), np.empty(n)
    for i, goal in enumerate(state.candidates.positions):
        commands = plan(cfg, state.slam.pose, goal)
        if mode == "belief":
            vmap = (ctx.predicted_map(commands) if ctx is not None
                        else _belief_map_exact(state, commands, relinearise))
        elif mode == "oracle":
            vmap = _oracle_map(state, commands, exact)
        else:
            raise ValueError(f"em.mode must be belief or oracle, got {mode!r}")
        util[i], alpha[i] = utility(cfg, vmap)
        cost[i] = path_cost(cfg, commands)
    raw = u0 - util - alpha * cost
    return Rewards(raw, normalise(raw), util, alpha, cost, u0)


def needs_simulator(cfg: Config) -> bool:
    """Whether EM under ``cfg`` reads the true simulator (oracle mode, quirk Q4): the policies that
    run it set ``uses_simulator`` from this."""
    return cfg.em.mode == "oracle"


class EMPolicy:
    """Arg-max of r_a over the candidates; exact ties broken by the policy's own Generator."""

    name = "em"

    def __init__(self, cfg: Config, rng: np.random.Generator, exact: bool = False, **em: Any) -> None:
        """``em``: fields of the config's ``em`` section for this policy only (e.g. ``alpha_start=3``;
        ``explore-bench run --policy-arg em.alpha_start=3``), checked by ``explore.config.override``.
        In oracle mode the policy reads the true simulator (``uses_simulator``)."""
        if not isinstance(exact, bool):
            raise ValueError(f"exact must be true or false, got {exact!r}")
        self.cfg, self.rng, self.exact = (override(cfg, {"em": em}) if em else cfg), rng, exact
        self.uses_simulator = needs_simulator(self.cfg)

    def decide(self, state: DecisionState) -> Decision:
        if state.cfg is not self.cfg:
            state = dataclasses.replace(state, cfg=self.cfg)
        rw = em_rewards(state, exact=self.exact)
        best = np.flatnonzero(rw.raw == rw.raw.max())
        choice = int(best[0]) if best.size == 1 else int(self.rng.choice(best))
        extras = {"reward": rw.raw, "reward_normalised": rw.normalised, "utility_after": rw.utility,
                  "alpha": rw.alpha, "path_cost": rw.cost}
        return Decision(choice, rw.normalised, state.candidates.positions[choice].copy(), extras)
