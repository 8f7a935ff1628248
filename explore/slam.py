"""GTSAM iSAM2 SLAM with every pose's and landmark's marginal after every step (docs/algorithm.md §2).

The marginals are those of the linear system at iSAM2's linearisation point
(``isam.getLinearizationPoint()``), what iSAM2's own ``marginalCovariance`` and the authors'
FastMarginals compute (docs/metrics.md says why). By default ``Slam.marginals`` updates them
incrementally from one step to the next (``explore.incremental``: exact low-rank updates through
the variables the new factors touch) and recomputes them from scratch (``Slam.recompute_state``:
the algebra below, on an information matrix assembled from cached Jacobians) in a step where
iSAM2 moved its linearisation point. ``Slam(..., incremental=False)`` recomputes every step.
docs/performance.md has the measurements behind these choices.

Scratch path for the marginals (``fast_marginals``). The factor graph is a chain of poses (prior on
x0, odometry between consecutive poses) plus pose-landmark bearing-range factors, so the
information matrix, ordered landmarks first, is

    Lambda = [[C, B^T], [B, A]]

with C block-diagonal (2x2 per landmark), A block-tridiagonal over the poses (half bandwidth 5)
and B sparse. With W = A^-1 B and the landmark Schur complement S = C - B^T W (2M x 2M, M <= 50):

    Sigma_LL = S^-1,       Sigma_PP = A^-1 + W S^-1 W^T.

The diagonal blocks of A^-1 come from a banded Cholesky factor by the Takahashi recursion
(selected inversion, O(P)); W from a banded solve. Everything is exact: the test suite checks every
block against ``gtsam.Marginals`` on the same graph at the same linearisation point. The Jacobians
are gtsam's own (``linearize`` + ``sparseJacobian_``), so there is no second model to keep in step;
the incremental path linearises the few new factors of a step with gtsam too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gtsam
import numba
import numpy as np
import scipy.linalg
import scipy.sparse as sp
from gtsam.symbol_shorthand import L, X

from explore.config import Config
from explore.geometry import compose
from explore.incremental import IncrementalState
from explore.robot import Measurements

#: The incremental state is rebuilt from scratch after this many incremental steps in a row, even
#: when iSAM2 relinearised nothing, so that round-off cannot accumulate without bound (the drift
#: measured over long runs without a refresh is in docs/performance.md).
REFRESH_STEPS = 200

#: A step that relinearised nothing reads from gtsam only the variables whose delta changed
#: (``Slam._read_changed``), unless more than this fraction of them changed: then reading the whole
#: estimate at once is cheaper than key by key.
PARTIAL_READ_FRACTION = 0.25


class SlamError(RuntimeError):
    """A gtsam failure inside a trial, with the state it happened in."""


@dataclass(frozen=True)
class _Factorisation:
    """What the fast path leaves behind: the banded Cholesky factor of A, W = A^-1 B and
    T = W Sigma_LL (both (3P, 2M)), Sigma_LL (2M, 2M)."""

    ub: np.ndarray
    W: np.ndarray
    T: np.ndarray
    sll: np.ndarray


@dataclass(frozen=True)
class _IncrementalView:
    """The incremental state at one version, with the column indices of [x_last, landmarks in id
    order]."""

    state: IncrementalState
    version: int
    cols: np.ndarray


@dataclass(frozen=True)
class Marginals:
    """pose_cov (P, 3, 3) body-frame pose marginals; landmark_cov (M, 2, 2) in landmark-id order."""

    pose_cov: np.ndarray
    landmark_cov: np.ndarray
    factorisation: _Factorisation | _IncrementalView | None = None

    def last_pose_and_landmark_columns(self) -> tuple[np.ndarray, np.ndarray]:
        """Columns of the joint covariance for S = (x_last, l_1 .. l_M), landmarks in id order.

        Returns G (3P, 3 + 2M), the covariance of every pose with S, and Sigma_SS (3 + 2M, 3 + 2M)
        (new arrays). Needs the fast path's factorisation or the incremental state of this step."""
        f = self.factorisation
        if f is None:
            raise ValueError("these marginals were not computed by fast_marginals")
        if isinstance(f, _IncrementalView):
            if f.state.version != f.version:
                raise ValueError("these marginals are stale: their SLAM has stepped since (take the columns "
                                 "before stepping, or from a Slam.copy())")
            return f.state.G_columns(f.cols), f.state.H[np.ix_(f.cols, f.cols)]
        npd = f.ub.shape[1]
        e_last = np.zeros((npd, 3))
        e_last[npd - 3:, :] = np.eye(3)
        col_last = scipy.linalg.cho_solve_banded((f.ub, False), e_last, check_finite=False)
        if f.W.shape[1]:
            col_last = col_last + f.T @ f.W[npd - 3:].T
        G = np.concatenate([col_last, -f.T], axis=1)
        nl = f.W.shape[1]
        sss = np.empty((3 + nl, 3 + nl))
        sss[:3, :3] = self.pose_cov[-1]
        sss[:3, 3:] = -f.T[npd - 3:]
        sss[3:, :3] = -f.T[npd - 3:].T
        sss[3:, 3:] = f.sll
        return G, sss


@numba.njit(cache=True)
def _banded_selected_inverse(ub: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """Band of Z = A^-1 from the upper banded Cholesky factor (LAPACK storage, ub[u + i - j, j] =
    U[i, j]); returns zb in the same storage: zb[u + i - j, j] = Z[i, j] for 0 <= j - i <= u."""
    u = ub.shape[0] - 1
    n = ub.shape[1]
    zb = np.zeros_like(ub)
    for i in range(n - 1, -1, -1):
        uii = ub[u, i]
        kmax = min(i + u, n - 1)
        for j in range(kmax, i - 1, -1):
            acc = 0.0
            for k in range(i + 1, kmax + 1):
                # Z[k, j] by symmetry, both indices within the band of row i
                if k <= j:
                    zkj = zb[u + k - j, j]
                else:
                    zkj = zb[u + j - k, k]
                acc += ub[u + i - k, k] * zkj
            val = -acc / uii
            if j == i:
                val += 1.0 / (uii * uii)
            zb[u + i - j, j] = val
    return zb


def _pose_blocks_from_band(zb: np.ndarray, n_poses: int) -> np.ndarray:
    """3x3 diagonal blocks (P, 3, 3) from the band storage of a symmetric matrix."""
    u = zb.shape[0] - 1
    out = np.empty((n_poses, 3, 3))
    cols = 3 * np.arange(n_poses)
    for a in range(3):
        for b in range(a, 3):
            v = zb[u + a - b, cols + b]
            out[:, a, b] = v
            out[:, b, a] = v
    return out


def _information(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n_landmarks: int,
                 n_poses: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """The information matrix JᵀJ of gtsam's linearisation of ``graph`` at ``values`` (landmark
    columns first, then the poses), and its pose block in upper banded form (bandwidth 5: the pose
    chain couples neighbours only)."""
    sj = graph.linearize(values).sparseJacobian_()
    rows = sj[0].astype(np.int64) - 1
    cols = sj[1].astype(np.int64) - 1
    nl, npd = 2 * n_landmarks, 3 * n_poses
    keep = cols < nl + npd  # drop the right-hand side column
    J = sp.csr_matrix((sj[2][keep], (rows[keep], cols[keep])), shape=(int(rows.max()) + 1, nl + npd))
    info = (J.T @ J).tocsr()
    A = info[nl:, nl:].tocsr()
    u = 5
    ab = np.zeros((u + 1, npd))
    for k in range(u + 1):
        ab[u - k, k:] = A.diagonal(k)
    return info, ab


def fast_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n_landmarks: int,
                   n_poses: int) -> Marginals:
    """All pose and landmark marginals of ``graph`` linearised at ``values`` (see module doc).

    The graph's keys must be landmarks L(j) (any ids) and poses X(0..P-1) forming a chain."""
    info, ab = _information(graph, values, n_landmarks, n_poses)
    nl, npd = 2 * n_landmarks, 3 * n_poses
    ub = scipy.linalg.cholesky_banded(ab, lower=False, check_finite=False)
    zb = _banded_selected_inverse(ub)
    pose_cov = _pose_blocks_from_band(zb, n_poses)
    if n_landmarks == 0:
        empty = np.empty((npd, 0))
        return Marginals(pose_cov, np.empty((0, 2, 2)), _Factorisation(ub, empty, empty, np.empty((0, 0))))
    B = info[nl:, :nl]
    C = info[:nl, :nl].toarray()
    W = scipy.linalg.cho_solve_banded((ub, False), B.toarray(), check_finite=False)
    S = C - B.T @ W
    S = 0.5 * (S + S.T)
    cho = scipy.linalg.cho_factor(S, check_finite=False)
    sll = scipy.linalg.cho_solve(cho, np.eye(nl), check_finite=False)
    T = W @ sll
    pose_cov += T.reshape(n_poses, 3, nl) @ W.reshape(n_poses, 3, nl).transpose(0, 2, 1)
    idx = np.arange(n_landmarks)
    lm_cov = np.empty((n_landmarks, 2, 2))
    for a in range(2):
        for b in range(2):
            lm_cov[:, a, b] = sll[2 * idx + a, 2 * idx + b]
    return Marginals(pose_cov, lm_cov, _Factorisation(ub, W, T, sll))


@numba.njit(cache=True)
def _band_solve_rows(ub: np.ndarray, X: np.ndarray) -> None:  # pragma: no cover - compiled
    """In place X <- A^-1 X for A = U^T U, U upper banded (LAPACK storage, as ``cholesky_banded``),
    X (n, k) row-major: the right-hand sides are swept row by row, so every inner loop runs over
    contiguous memory (``cho_solve_banded`` solves one column at a time). Each row is accumulated in
    a private buffer, which lets the compiler vectorise the inner loop."""
    u = ub.shape[0] - 1
    n, k = X.shape
    acc = np.empty(k)
    for i in range(n):  # U^T y = x
        for j in range(k):
            acc[j] = X[i, j]
        for m in range(max(0, i - u), i):
            c = ub[u + m - i, i]
            for j in range(k):
                acc[j] -= c * X[m, j]
        d = 1.0 / ub[u, i]
        for j in range(k):
            X[i, j] = acc[j] * d
    for i in range(n - 1, -1, -1):  # U w = y
        for j in range(k):
            acc[j] = X[i, j]
        for m in range(i + 1, min(n, i + u + 1)):
            c = ub[u + i - m, m]
            for j in range(k):
                acc[j] -= c * X[m, j]
        d = 1.0 / ub[u, i]
        for j in range(k):
            X[i, j] = acc[j] * d


@numba.njit(cache=True)
def _add_block_products(D: np.ndarray, T: np.ndarray, W: np.ndarray) -> None:  # pragma: no cover - compiled
    """In place D[p] += T[3p:3p+3] @ W[3p:3p+3]^T for every pose p."""
    n = D.shape[0]
    k = T.shape[1]
    for p in range(n):
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for j in range(k):
                    acc += T[3 * p + a, j] * W[3 * p + b, j]
                D[p, a, b] += acc


@numba.njit(cache=True)
def _assemble(n_poses, Jp, odo, mp, ml, Jx, Jl, ab, C, Bm):  # pragma: no cover - compiled  # noqa: C901 (a compiled kernel: splitting it costs speed)
    """The information matrix from whitened Jacobian blocks: the prior Jp (3, 3) on x0, odometry
    odo (P-1, 3, 6) = [J0 | J1] on (x_k, x_k+1), measurements Jx (N, 2, 3), Jl (N, 2, 2) on
    (x_mp, l_ml). Writes the pose block A into ab (LAPACK upper band storage, bandwidth 5), the
    landmark block into C (2M, 2M) and the pose-landmark blocks Jx^T Jl into Bm (N, 3, 2)."""
    u = 5
    for a in range(3):
        for b in range(a, 3):
            acc = 0.0
            for r in range(3):
                acc += Jp[r, a] * Jp[r, b]
            ab[u + a - b, b] += acc
    for k in range(n_poses - 1):
        i0 = 3 * k
        for a in range(6):
            for b in range(a, 6):
                acc = 0.0
                for r in range(3):
                    acc += odo[k, r, a] * odo[k, r, b]
                ab[u + a - b, i0 + b] += acc
    for m in range(mp.shape[0]):
        i0, l0 = 3 * mp[m], 2 * ml[m]
        for a in range(3):
            for b in range(a, 3):
                acc = 0.0
                for r in range(2):
                    acc += Jx[m, r, a] * Jx[m, r, b]
                ab[u + a - b, i0 + b] += acc
            for b in range(2):
                acc = 0.0
                for r in range(2):
                    acc += Jx[m, r, a] * Jl[m, r, b]
                Bm[m, a, b] = acc
        for a in range(2):
            for b in range(2):
                acc = 0.0
                for r in range(2):
                    acc += Jl[m, r, a] * Jl[m, r, b]
                C[l0 + a, l0 + b] += acc


@numba.njit(cache=True)
def _scatter_B(W, mp, ml, Bm):  # pragma: no cover - compiled
    """W (3P, 2M) = B, the pose-landmark block, from the per-measurement blocks (W zeroed)."""
    for m in range(mp.shape[0]):
        for a in range(3):
            for b in range(2):
                W[3 * mp[m] + a, 2 * ml[m] + b] += Bm[m, a, b]


@numba.njit(cache=True)
def _schur_from_blocks(S, W, mp, ml, Bm):  # pragma: no cover - compiled
    """In place S -= B^T W, with B given by its per-measurement blocks."""
    k = W.shape[1]
    for m in range(mp.shape[0]):
        i0, l0 = 3 * mp[m], 2 * ml[m]
        for b in range(2):
            for a in range(3):
                c = Bm[m, a, b]
                for j in range(k):
                    S[l0 + b, j] -= c * W[i0 + a, j]


def bearing_range_jacobians_whitened(poses: np.ndarray, points: np.ndarray,
                                     weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whitened Jacobians of gtsam's BearingRangeFactor2D, vectorised: poses (N, 3), points (N, 2),
    weights (2,) = 1 / (sigma_bearing, sigma_range). Returns Jx (N, 2, 3) (right perturbation of
    the pose) and Jl (N, 2, 2). They do not depend on the measured values (the bearing error is
    Rot2's local coordinates, whose derivative is 1)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    dx, dy = points[:, 0] - poses[:, 0], points[:, 1] - poses[:, 1]
    qx, qy = c * dx + s * dy, -s * dx + c * dy
    r2 = qx * qx + qy * qy
    r = np.sqrt(r2)
    n = poses.shape[0]
    jx, jl = np.zeros((n, 2, 3)), np.empty((n, 2, 2))
    jx[:, 0, 0], jx[:, 0, 1], jx[:, 0, 2] = qy / r2, -qx / r2, -1.0
    jx[:, 1, 0], jx[:, 1, 1] = -qx / r, -qy / r
    g0, g1 = -qy / r2, qx / r2
    jl[:, 0, 0], jl[:, 0, 1] = g0 * c - g1 * s, g0 * s + g1 * c
    jl[:, 1, 0], jl[:, 1, 1] = dx / r, dy / r
    jx *= weights[None, :, None]
    jl *= weights[None, :, None]
    return jx, jl


def _state_from_information(ab: np.ndarray, C: np.ndarray, fill_B, schur, landmark_ids: np.ndarray,
                            n_poses: int, reuse: IncrementalState | None) -> IncrementalState:
    """The algebra of ``fast_marginals``, written straight into an incremental state's buffers.
    ab: the pose block A in upper band storage; C: the landmark block; fill_B(W) writes B into the
    zeroed (3P, 2M) W; schur(S, W) subtracts B^T W from S = C (after W = A^-1 B)."""
    n_landmarks = len(landmark_ids)
    nl, npd = 2 * n_landmarks, 3 * n_poses
    ub = scipy.linalg.cholesky_banded(ab, lower=False, check_finite=False)
    if reuse is not None and reuse.fits(n_poses, n_landmarks):
        st = reuse
        st.n_poses, st.n_l, st.version, st.steps_since_full = n_poses, nl, st.version + 1, 0
    else:
        st = IncrementalState(n_poses, n_landmarks)
    st.order = [int(j) for j in landmark_ids]
    st.D[:] = _pose_blocks_from_band(_banded_selected_inverse(ub), n_poses)
    Gx, W, H = st.Gx, st.GL, st.H
    Gx[:] = 0.0
    Gx[npd - 3:] = np.eye(3)
    _band_solve_rows(ub, Gx)  # Z = A^-1 E_last
    if nl == 0:
        H[:3, :3] = st.D[n_poses - 1]
        return st
    W[:] = 0.0
    fill_B(W)
    _band_solve_rows(ub, W)  # W = A^-1 B
    S = C.copy()
    schur(S, W)
    S = 0.5 * (S + S.T)
    cho = scipy.linalg.cho_factor(S, check_finite=False)
    sll = scipy.linalg.cho_solve(cho, np.eye(nl), check_finite=False)
    w_last = W[npd - 3:].copy()
    chunk = 3 * 256
    for lo in range(0, npd, chunk):  # T = W Sigma_LL; D += T W^T blocks; GL = -T, in place
        hi = min(npd, lo + chunk)
        t = W[lo:hi] @ sll
        _add_block_products(st.D[lo // 3:hi // 3], t, W[lo:hi])
        W[lo:hi] = -t
    t_last = -W[npd - 3:]  # T at x_last
    Gx -= W @ w_last.T  # Z + T W_last^T, W now holding -T
    H[3:, 3:] = sll
    H[:3, 3:] = -t_last
    H[3:, :3] = -t_last.T
    H[:3, :3] = st.D[n_poses - 1]
    return st


def scratch_state(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, landmark_ids: np.ndarray,
                  n_poses: int, reuse: IncrementalState | None = None) -> IncrementalState:
    """The incremental state from scratch, from gtsam's linearisation of the whole graph (as
    ``fast_marginals``): one row-major banded solve for W = A^-1 B (in the landmark columns) and
    A^-1 E_last (in the x_last columns), then T = W Sigma_LL in chunks. ``reuse``: a state nobody
    else holds, whose buffers are overwritten (its version moves on), which saves the page faults
    of fresh 10 MB arrays. ``Slam`` assembles the same matrix from cached Jacobians instead
    (``Slam.recompute_state``)."""
    n_landmarks = len(landmark_ids)
    info, ab = _information(graph, values, n_landmarks, n_poses)
    nl = 2 * n_landmarks
    B = info[nl:, :nl].tocoo()
    Bt = info[:nl, nl:]

    def fill_B(W):
        W[B.row, B.col] = B.data

    def schur(S, W):
        S -= Bt @ W

    return _state_from_information(ab, info[:nl, :nl].toarray(), fill_B, schur, landmark_ids, n_poses, reuse)


def exact_marginals(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, landmark_ids: np.ndarray,
                    n_poses: int) -> Marginals:
    """The slow reference: one ``gtsam.Marginals`` and a ``marginalCovariance`` per key."""
    m = gtsam.Marginals(graph, values)
    pose = np.stack([m.marginalCovariance(X(i)) for i in range(n_poses)])
    lm = (np.stack([m.marginalCovariance(L(int(j))) for j in landmark_ids])
          if len(landmark_ids) else np.empty((0, 2, 2)))
    return Marginals(pose, lm)


@dataclass(frozen=True)
class _Pending:
    """One step's new factors (odometry first, then one bearing-range factor per measurement), the
    ids of the landmarks they map for the first time, and whether iSAM2 may have relinearised
    (it reports relinearised variables on every relinearisation check, also when none moved)."""

    factors: gtsam.NonlinearFactorGraph
    new_ids: frozenset
    flagged: bool


class Slam:
    """iSAM2 over poses x_0..x_{P-1} and the landmarks seen so far (known data association).

    Keeps plain arrays of what it was given (odometry, measurement factors) beside gtsam, for the
    exploration graph and for forward simulation.

    Marginal bookkeeping: after an update the step is pending; ``marginals()`` applies it to the
    incremental state (or recomputes), and so does the next ``step`` if nobody asked, so that the
    state is the same whichever steps the caller took marginals at.
    """

    #: Below this many poses every update reads the whole estimate: it is cheap there, and the
    #: comparison of the delta would cost more than it saves (``Slam._read_changed``).
    PARTIAL_READ_MIN_POSES = 1000

    def __init__(self, cfg: Config, prior_pose: np.ndarray, first: Measurements, incremental: bool = True) -> None:
        self.cfg = cfg
        self.incremental = incremental
        self._qr = False  # iSAM2 factorises by Cholesky until a step needs QR (_rebuild_with_qr)
        self.qr_fallback_step = -1  # the pose index of the step that fell back to QR (-1: none)
        self._inc: IncrementalState | None = None
        self._inc_owned = True
        self._pending: _Pending | None = None
        self.full_recomputes = 0
        self.odometry_relinearised = 0  # odometry factors whose cached Jacobian had to be redone
        # iSAM2's linearisation point as last checked, and the variables inserted since (the values
        # they were inserted with): to tell whether a step flagged for relinearisation changed it
        self._lin_ref = (np.empty((0, 3)), np.empty(0, dtype=np.int64), np.empty((0, 2)))
        self._unchecked: list[gtsam.Values] = []
        # whitened odometry Jacobians [J0 | J1] at the linearisation point, factor k on (x_k, x_k+1),
        # valid where _odo_ok (cleared when either pose's linearisation point moves)
        self._odo_factors: list = []
        self._odo_J = np.zeros((64, 3, 6))
        self._odo_ok = np.zeros(64, dtype=bool)
        m, s = cfg.motion, cfg.sensor
        self._odom_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([m.sigma_xy, m.sigma_xy, m.sigma_theta]))
        self._meas_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([s.sigma_bearing, s.sigma_range]))
        self._meas_weights = 1.0 / np.array([s.sigma_bearing, s.sigma_range])
        prior_info = np.diag(1.0 / np.square(np.asarray(m.prior_sigmas)))
        self._prior_noise = gtsam.noiseModel.Gaussian.Information(prior_info)
        self.isam = gtsam.ISAM2()
        self.odometry: list[np.ndarray] = []
        self.meas_pose: list[int] = []
        self.meas_landmark: list[int] = []
        self.meas_bearing: list[float] = []
        self.meas_range: list[float] = []
        self._arrays: dict[str, np.ndarray] = {}  # read-only array views of the lists above (_as_array)
        self.landmark_ids = np.empty(0, dtype=np.int64)
        self.poses = np.empty((0, 3))
        self.landmarks = np.empty((0, 2))
        self._marginals: Marginals | None = None
        # the estimate (gtsam Values, updated in place where only a few variables changed) and
        # iSAM2's delta of the last read (Slam._read_changed)
        self._estimate: gtsam.Values | None = None
        self._delta: np.ndarray | None = None
        self._delta_ids = np.empty(0, dtype=np.int64)  # the key vector of Slam._delta_vector
        self._delta_keys: Any = gtsam.KeyVector()
        self._delta_key_poses = 0
        self.estimate_reads_full = 0  # steps that read the whole estimate / only what changed
        self.estimate_reads_partial = 0
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        pose0 = np.asarray(prior_pose, dtype=float)
        self._prior_factor = gtsam.PriorFactorPose2(X(0), gtsam.Pose2(*pose0), self._prior_noise)
        graph.add(self._prior_factor)
        values.insert(X(0), gtsam.Pose2(*pose0))
        self._add_measurements(graph, values, 0, pose0, first)
        self._update(graph, values, 1)

    @property
    def n_poses(self) -> int:
        return int(self.poses.shape[0])

    @property
    def n_landmarks(self) -> int:
        return int(self.landmark_ids.shape[0])

    @property
    def pose(self) -> np.ndarray:
        """Current estimated pose (3,)."""
        return self.poses[-1]

    def _add_measurements(self, graph, values, i: int, guess: np.ndarray, meas: Measurements) -> None:
        known = set(self.landmark_ids.tolist())
        for j, b, r in zip(meas.ids.tolist(), meas.bearing.tolist(), meas.range.tolist()):
            graph.add(gtsam.BearingRangeFactor2D(X(i), L(j), gtsam.Rot2(b), r, self._meas_noise))
            if j not in known:
                c, s_ = np.cos(guess[2] + b), np.sin(guess[2] + b)
                values.insert(L(j), np.array([guess[0] + r * c, guess[1] + r * s_]))
                known.add(j)
            self.meas_pose.append(i)
            self.meas_landmark.append(j)
            self.meas_bearing.append(b)
            self.meas_range.append(r)

    def _update(self, graph, values, n_poses: int) -> None:
        known = set(self.landmark_ids.tolist())
        rebuilt = False
        try:
            result = self.isam.update(graph, values)
            flagged = result.getVariablesRelinearized() > 0
            # this step's measurements are the last graph.size() - 1 (after the prior or the odometry)
            seen = self.meas_landmark[len(self.meas_landmark) - (graph.size() - 1):]
            ids = np.array(sorted(known.union(seen)), dtype=np.int64)
            delta = self._delta_vector(ids, n_poses) if n_poses >= self.PARTIAL_READ_MIN_POSES else None
            read: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None
            if not flagged and self._delta is not None and delta is not None:
                read = self._read_changed(ids, n_poses, delta)
            if read is None:
                read = self._read_all(delta)
        except RuntimeError as exc:  # gtsam raises RuntimeError subclasses
            if "Indeterminate" not in str(exc) or self._qr or self._estimate is None:
                raise SlamError(
                    f"gtsam iSAM2 update failed at pose {n_poses - 1} "
                    f"({n_poses} poses, {self.n_landmarks} landmarks): {exc}"
                ) from exc
            result, self._estimate = self._rebuild_with_qr(values, n_poses, exc)
            rebuilt = flagged = True
            ids = np.array(sorted(set(self.meas_landmark)), dtype=np.int64)
            read = self._read_all(self._delta_vector(ids, n_poses))
        self.poses, self.landmarks, self._delta = read
        if not (np.isfinite(self.poses).all() and np.isfinite(self.landmarks).all()):
            raise SlamError(
                f"gtsam iSAM2 estimate is not finite at pose {n_poses - 1} "
                f"({n_poses} poses, {len(set(self.meas_landmark))} landmarks)"
            )
        self.landmark_ids = ids
        self._marginals = None
        new = frozenset(j for j in self.landmark_ids.tolist() if j not in known)
        self._pending = _Pending(graph, new, rebuilt or flagged)
        self._unchecked.append(values)

    def _read_all(self, delta: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """The whole estimate from gtsam (``calculateEstimate``): poses, landmarks (id order) and
        iSAM2's delta of this step (``_delta_vector``, None below PARTIAL_READ_MIN_POSES), the
        arrays of the step."""
        est = self.isam.calculateEstimate()
        self._estimate = est
        self.estimate_reads_full += 1
        poses = gtsam.utilities.extractPose2(est).reshape(-1, 3)
        lms = gtsam.utilities.extractPoint2(est).reshape(-1, 2)
        return poses, lms, delta

    def _delta_vector(self, ids: np.ndarray, n_poses: int) -> np.ndarray:
        """iSAM2's delta as one vector: the landmarks in id order, then the poses (gtsam's
        ``VectorValues.vector(keys)``, about half the time of the whole ``vector()``). The keys are
        a ``gtsam.KeyVector`` (a Python list is converted at every call, which doubles the cost at
        5000 poses) that grows with the poses and is rebuilt only when a landmark is added."""
        if not np.array_equal(self._delta_ids, ids) or self._delta_key_poses > n_poses:
            self._delta_ids = ids
            self._delta_keys = gtsam.KeyVector([L(int(j)) for j in ids.tolist()] + [X(i) for i in range(n_poses)])
        else:
            for i in range(self._delta_key_poses, n_poses):
                self._delta_keys.append(X(i))
        self._delta_key_poses = n_poses
        return self.isam.getDelta().vector(self._delta_keys)

    def _read_changed(self, ids: np.ndarray, n_poses: int,
                      delta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The estimate after an update that relinearised nothing, read from gtsam only for the
        variables whose delta changed (and the new ones): the estimate of a variable is its
        linearisation point retracted by its delta, and with no relinearisation the linearisation
        point of an old variable is the one of the last step, so a variable whose delta is bit for
        bit the last step's has the same estimate. Each changed one is read with iSAM2's
        ``calculateEstimate(key)``, the same retraction ``calculateEstimate()`` applies to every
        variable. None (read everything) where more than ``PARTIAL_READ_FRACTION`` of the
        variables changed, which costs more key by key."""
        old_ids, p0 = self.landmark_ids, self.n_poses
        nl = 2 * ids.size
        old_d = self._delta
        assert old_d is not None
        old_nl = 2 * old_ids.size
        pos = np.searchsorted(ids, old_ids)  # the old landmarks' rows in the new order
        lm_moved = np.any(delta[:nl].reshape(-1, 2)[pos] != old_d[:old_nl].reshape(-1, 2), axis=1)
        pose_moved = np.any(delta[nl:nl + 3 * p0].reshape(-1, 3) != old_d[old_nl:].reshape(-1, 3), axis=1)
        added = np.ones(ids.size, dtype=bool)
        added[pos] = False
        lm_read = np.concatenate([pos[lm_moved], np.flatnonzero(added)])
        pose_read = np.concatenate([np.flatnonzero(pose_moved), np.arange(p0, n_poses)])
        if lm_read.size + pose_read.size > PARTIAL_READ_FRACTION * (ids.size + n_poses):
            return None
        est = self._estimate
        assert est is not None
        poses = np.empty((n_poses, 3))
        poses[:p0] = self.poses
        for i in pose_read.tolist():
            p = self.isam.calculateEstimatePose2(X(i))
            poses[i] = (p.x(), p.y(), p.theta())
            if i < p0:
                est.update(X(i), p)
            else:
                est.insert(X(i), p)
        lms = np.empty((ids.size, 2))
        lms[pos] = self.landmarks
        for k in lm_read.tolist():
            j = int(ids[k])
            q = self.isam.calculateEstimatePoint2(L(j))
            lms[k] = q
            if est.exists(L(j)):
                est.update(L(j), q)
            else:
                est.insert(L(j), q)
        self.estimate_reads_partial += 1
        return poses, lms, delta

    def _rebuild_with_qr(self, values: gtsam.Values, n_poses: int, exc: Exception):
        """The fallback when iSAM2's Cholesky factorisation finds the system indeterminate (a rare
        ill-conditioned step; seen once in 300 large-map trials): the whole problem (prior, every
        odometry and bearing-range factor, from this object's own records) goes into a fresh iSAM2
        that factorises by QR, linearised at the last estimate plus the new variables, and this
        trial keeps QR from here on. The incremental marginal state is recomputed from scratch at
        the next marginals (the linearisation point moved). Returns (update result, estimate)."""
        graph = gtsam.NonlinearFactorGraph()
        graph.add(self._prior_factor)
        for f in self._odo_factors:
            graph.add(f)
        for i, j, b, r in zip(self.meas_pose, self.meas_landmark, self.meas_bearing, self.meas_range):
            graph.add(gtsam.BearingRangeFactor2D(X(i), L(j), gtsam.Rot2(b), r, self._meas_noise))
        start = gtsam.Values(self.estimate())
        start.insert(values)
        params = gtsam.ISAM2Params()
        params.setFactorization("QR")
        self.isam, self._qr, self.qr_fallback_step = gtsam.ISAM2(params), True, n_poses - 1
        try:
            result = self.isam.update(graph, start)
            est = self.isam.calculateEstimate()
        except RuntimeError as exc2:
            raise SlamError(
                f"gtsam iSAM2 update failed at pose {n_poses - 1} ({n_poses} poses, {self.n_landmarks} "
                f"landmarks), with Cholesky and again with QR: {exc2}"
            ) from exc
        # every cached linearisation is stale: recompute the marginal state and the odometry Jacobians
        self._inc, self._inc_owned = None, True
        self._odo_ok[:] = False
        self._lin_ref = (np.empty((0, 3)), np.empty(0, dtype=np.int64), np.empty((0, 2)))
        return result, est

    def step(self, u: np.ndarray, meas: Measurements) -> None:
        """Add the odometry factor for command u (3,), the measurement factors, one iSAM2 update."""
        if self._pending is not None:  # nobody took this step's marginals: keep the state in step
            self._advance()
        i = self.n_poses
        u = np.asarray(u, dtype=float)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        odo = gtsam.BetweenFactorPose2(X(i - 1), X(i), gtsam.Pose2(*u), self._odom_noise)
        graph.add(odo)
        self._odo_factors.append(odo)
        if len(self._odo_factors) > self._odo_ok.shape[0]:
            cap = 2 * len(self._odo_factors)
            J, ok = np.zeros((cap, 3, 6)), np.zeros(cap, dtype=bool)
            J[:self._odo_ok.shape[0]], ok[:self._odo_ok.shape[0]] = self._odo_J, self._odo_ok
            self._odo_J, self._odo_ok = J, ok
        self._odo_ok[i - 1] = False
        guess = compose(self.poses[-1], u)
        values.insert(X(i), gtsam.Pose2(*guess))
        self.odometry.append(u)
        self._add_measurements(graph, values, i, guess, meas)
        self._update(graph, values, i + 1)

    def copy(self, share_marginals: bool = True) -> Slam:
        """An independent copy (``gtsam.ISAM2(isam)`` is the copy constructor; ISAM2 cannot be
        pickled or deep-copied). Arrays are shared: they are replaced on update, never mutated.
        The incremental marginal state is shared until either side changes it (copy on write);
        ``share_marginals=False`` copies it now instead."""
        new = Slam.__new__(Slam)
        new.__dict__.update(self.__dict__)
        if share_marginals or self._inc is None:
            self._inc_owned = new._inc_owned = False
        else:
            new._inc, new._inc_owned = self._inc.copy(), True
        new.isam = gtsam.ISAM2(self.isam)
        new._estimate = gtsam.Values(self.estimate())
        new._delta_keys = gtsam.KeyVector(self._delta_keys)
        new.odometry = list(self.odometry)
        new._unchecked = list(self._unchecked)
        new._odo_factors = list(self._odo_factors)
        new._odo_J, new._odo_ok = self._odo_J.copy(), self._odo_ok.copy()
        new.meas_pose, new.meas_landmark = list(self.meas_pose), list(self.meas_landmark)
        new.meas_bearing, new.meas_range = list(self.meas_bearing), list(self.meas_range)
        new._arrays = dict(self._arrays)  # the arrays are read-only, so they can be shared
        return new

    def graph(self) -> gtsam.NonlinearFactorGraph:
        return self.isam.getFactorsUnsafe()

    def estimate(self) -> gtsam.Values:
        """The current estimate (this object's own Values, updated in place at the next step where
        only a few variables changed: copy it to keep it)."""
        assert self._estimate is not None
        return self._estimate

    def linearization_point(self) -> gtsam.Values:
        """iSAM2's linearisation point (a reference into iSAM2: copy it to keep it)."""
        return self.isam.getLinearizationPoint()

    def marginals(self) -> Marginals:
        """Every pose's and mapped landmark's marginal at iSAM2's linearisation point (cached per
        step): incremental by default, from scratch where iSAM2 relinearised (module doc)."""
        if self._marginals is None:
            try:
                self._advance()
            except (np.linalg.LinAlgError, ValueError, RuntimeError) as exc:
                raise SlamError(
                    f"marginal recovery failed at pose {self.n_poses - 1} "
                    f"({self.n_poses} poses, {self.n_landmarks} landmarks): {exc}"
                ) from exc
            self._marginals = self._marginals_of_state()
        return self._marginals

    def scratch_marginals(self) -> Marginals:
        """The same marginals recomputed from scratch (``fast_marginals`` at the linearisation point)."""
        return fast_marginals(self.graph(), self.linearization_point(), self.n_landmarks, self.n_poses)

    def exact_marginals(self) -> Marginals:
        """The slow reference: ``gtsam.Marginals`` at iSAM2's linearisation point."""
        return exact_marginals(self.graph(), self.linearization_point(), self.landmark_ids, self.n_poses)

    def _marginals_of_state(self) -> Marginals:
        inc = self._inc
        assert inc is not None
        lm_cols = np.array([inc.column_of(int(j)) for j in self.landmark_ids], dtype=np.int64)
        cols = np.concatenate([np.arange(3), np.stack([lm_cols, lm_cols + 1], 1).ravel()]).astype(np.int64)
        H = inc.H
        lm_cov = np.empty((lm_cols.size, 2, 2))
        for a in range(2):
            for b in range(2):
                lm_cov[:, a, b] = H[lm_cols + a, lm_cols + b]
        return Marginals(inc.D.copy(), lm_cov, _IncrementalView(inc, inc.version, cols))

    def _linearization_point_moved(self) -> bool:
        """Whether iSAM2's linearisation point differs from the one last checked plus the values
        the variables inserted since came with; takes the current one as the new reference and
        drops the cached odometry Jacobians of the poses that moved."""
        lp = self.linearization_point()
        poses = gtsam.utilities.extractPose2(lp).reshape(-1, 3)
        lms = gtsam.utilities.extractPoint2(lp).reshape(-1, 2)  # key order = id order
        ids = self.landmark_ids
        ref_poses, ref_ids, ref_lms = self._lin_ref
        exp_poses, exp_lms = np.full_like(poses, np.nan), np.full_like(lms, np.nan)
        exp_poses[:ref_poses.shape[0]] = ref_poses
        exp_lms[np.searchsorted(ids, ref_ids)] = ref_lms
        for values in self._unchecked:
            for key in values.keys():
                sym = gtsam.Symbol(key)
                if chr(sym.chr()) == "x":
                    p = values.atPose2(key)
                    exp_poses[sym.index()] = (p.x(), p.y(), p.theta())
                else:
                    exp_lms[np.searchsorted(ids, sym.index())] = values.atPoint2(key)
        moved_poses = np.any(poses != exp_poses, axis=1)
        moved = bool(moved_poses.any() or np.any(lms != exp_lms))
        n_odo = len(self._odo_factors)
        self._odo_ok[:n_odo] &= ~(moved_poses[:n_odo] | moved_poses[1:n_odo + 1])
        self._lin_ref = (poses, ids, lms)
        self._unchecked = []
        return moved

    def recompute_state(self, reuse: IncrementalState | None = None) -> IncrementalState:
        """The incremental state recomputed from scratch at the linearisation point (what a step
        where iSAM2 relinearised takes): the information matrix assembled from the cached odometry
        Jacobians (gtsam relinearises the factors of poses that moved), gtsam's prior Jacobian and
        the bearing-range Jacobians in closed form, then the algebra of ``fast_marginals``."""
        lp = self.linearization_point()
        poses = gtsam.utilities.extractPose2(lp).reshape(-1, 3)
        lms = gtsam.utilities.extractPoint2(lp).reshape(-1, 2)
        n_odo = len(self._odo_factors)
        for k in np.flatnonzero(~self._odo_ok[:n_odo]).tolist():
            self._odo_J[k] = self._odo_factors[k].linearize(lp).jacobian()[0]
            self._odo_ok[k] = True
            self.odometry_relinearised += 1
        Jp = self._prior_factor.linearize(lp).jacobian()[0]
        mp, ml_ids, _, _ = self.measurement_arrays()
        ml = np.searchsorted(self.landmark_ids, ml_ids)
        Jx, Jl = bearing_range_jacobians_whitened(poses[mp], lms[ml], self._meas_weights)
        n_poses, nl = self.n_poses, 2 * self.n_landmarks
        ab = np.zeros((6, 3 * n_poses))
        C = np.zeros((nl, nl))
        Bm = np.empty((mp.size, 3, 2))
        _assemble(n_poses, Jp, self._odo_J[:n_odo], mp, ml, Jx, Jl, ab, C, Bm)
        return _state_from_information(ab, C, lambda W: _scatter_B(W, mp, ml, Bm),
                                       lambda S, W: _schur_from_blocks(S, W, mp, ml, Bm),
                                       self.landmark_ids, n_poses, reuse)

    def _advance(self) -> None:
        """Apply the pending step to the incremental state, or recompute it (module doc)."""
        p = self._pending
        if p is None:
            return
        self._pending = None
        inc = self._inc
        relinearised = p.flagged and self._linearization_point_moved()
        if (inc is None or relinearised or not self.incremental or inc.steps_since_full >= REFRESH_STEPS
                or inc.n_poses != self.n_poses - 1):
            st = self.recompute_state(reuse=inc if self._inc_owned else None)
            self._inc, self._inc_owned = st, True
            self.full_recomputes += 1
            return
        if not self._inc_owned:
            self._inc, self._inc_owned = inc.copy(), True
            inc = self._inc
        lp = self.linearization_point()
        factors = p.factors
        jf = factors.at(0).linearize(lp)
        A, _ = jf.jacobian()
        inc.add_pose(A[:, 0:3], A[:, 3:6])
        self._odo_J[self.n_poses - 2], self._odo_ok[self.n_poses - 2] = A, True
        rows, lms = [], []
        for k in range(1, factors.size()):
            f = factors.at(k)
            j = gtsam.Symbol(f.keys()[1]).index()
            A, _ = f.linearize(lp).jacobian()
            if j in p.new_ids:
                inc.add_landmark(j, A[:, 0:3], A[:, 3:5])
            else:
                rows.append(A)
                lms.append(j)
        if rows:
            s_cols = np.concatenate([np.arange(3)] + [inc.column_of(j) + np.arange(2) for j in lms])
            At = np.zeros((2 * len(rows), s_cols.size))
            for r, A in enumerate(rows):
                At[2 * r:2 * r + 2, 0:3] = A[:, 0:3]
                At[2 * r:2 * r + 2, 3 + 2 * r:5 + 2 * r] = A[:, 3:5]
            inc.update(s_cols, At)
        inc.steps_since_full += 1

    def _as_array(self, name: str, dtype: type, width: int = 0) -> np.ndarray:
        """The list attribute ``name`` (only ever appended to) as a read-only array, (n,) or (n, width):
        the rows added since the last call are converted and appended to the cached array, so that a
        decision does not convert the whole history of a long trial again (np.asarray of a Python list
        of thousands of items took about 0.1 ms per list at 100 m)."""
        items = getattr(self, name)
        n = len(items)
        old = self._arrays.get(name)
        if old is not None and old.shape[0] == n:
            return old
        m = 0 if old is None else old.shape[0]  # the lists only grow; a copy keeps its own dict
        tail: np.ndarray = np.asarray(items[m:], dtype=dtype)
        tail = tail.reshape(-1, width) if width else tail.reshape(-1)
        arr = tail if m == 0 else np.concatenate([old, tail])
        arr.flags.writeable = False
        self._arrays[name] = arr
        return arr

    def odometry_array(self) -> np.ndarray:
        """Every odometry command, (n_poses - 1, 3), read-only."""
        return self._as_array("odometry", float, 3)

    def measurement_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(pose index, landmark id, bearing, range) of every measurement factor, in order added
        (read-only arrays)."""
        return (self._as_array("meas_pose", np.int64), self._as_array("meas_landmark", np.int64),
                self._as_array("meas_bearing", float), self._as_array("meas_range", float))
