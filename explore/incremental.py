"""Incremental marginal recovery at iSAM2's linearisation point (issue 13).

Between two steps, at a fixed linearisation point, the information matrix gains only the new
factors: the odometry factor (x_{k-1}, x_k), one bearing-range factor per landmark seen for the
first time (l, x_k) and one per known landmark measured again (l, x_k). With the whitened Jacobians
J of those factors, the joint covariance changes exactly as follows (no approximation):

* odometry: x_k = F x_{k-1} + w with F = -J1^-1 J0 and Cov(w) = (J1^T J1)^-1, so every covariance
  with x_k is the one with x_{k-1} times F^T, and Sigma_kk = F Sigma_{k-1} F^T + (J1^T J1)^-1;
* a new landmark: l = E x_k + v with E = -Jl^-1 Jx, the same propagation;
* re-observations: a Woodbury update through S = {x_k} + the landmarks measured,
  Sigma' = Sigma - Sigma_{.S} A^T (I + A Sigma_SS A^T)^-1 A Sigma_{S.}.

The state kept is what those updates need and what the episode and the EM planner read: every
pose's 3x3 marginal D, the covariance G of every pose with [x_last, every landmark] and the joint
covariance H of [x_last, every landmark]. A step costs O(P (3 + 2M) r) for r measurement rows,
O(P) for a step without re-observations, instead of a new factorisation.

iSAM2 relinearisation changes the Jacobians of every factor of a relinearised variable. A low-rank
correction would need the covariance columns of all the variables of those factors, which this
state does not hold (see docs/performance.md for the measurement behind the choice), so a step in
which iSAM2 relinearised anything is recomputed from scratch (``explore.slam.fast_marginals``).

Landmark columns are kept in insertion order (``order`` holds the ids); readers get them in id order.
Buffers grow by doubling and are updated in place: ``IncrementalState.copy`` makes an independent
copy, and a ``version`` counter lets views detect that the state has moved on.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def _rank_update(G, D, n_poses, n_cols, s_idx, At, K, KV):  # pragma: no cover - compiled
    """In place, for every pose i: U_i = G[3i:3i+3, s_idx] @ At (3 x r),
    G[3i:3i+3, :n_cols] -= U_i @ KV, D[i] -= U_i @ K @ U_i^T."""
    ns, r = At.shape
    u = np.empty((3, r))
    uk = np.empty((3, r))
    for i in range(n_poses):
        base = 3 * i
        for a in range(3):
            for c in range(r):
                acc = 0.0
                for q in range(ns):
                    acc += G[base + a, s_idx[q]] * At[q, c]
                u[a, c] = acc
        for a in range(3):
            for c in range(r):
                acc = 0.0
                for q in range(r):
                    acc += u[a, q] * K[q, c]
                uk[a, c] = acc
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for c in range(r):
                    acc += uk[a, c] * u[b, c]
                D[i, a, b] -= acc
        for a in range(3):
            row = base + a
            for j in range(n_cols):
                acc = 0.0
                for c in range(r):
                    acc += u[a, c] * KV[c, j]
                G[row, j] -= acc


@numba.njit(cache=True)
def _right_multiply_first3(G, n_rows, F_t):  # pragma: no cover - compiled
    """In place G[:n_rows, 0:3] = G[:n_rows, 0:3] @ F_t (3 x 3)."""
    tmp = np.empty(3)
    for i in range(n_rows):
        for b in range(3):
            tmp[b] = G[i, 0] * F_t[0, b] + G[i, 1] * F_t[1, b] + G[i, 2] * F_t[2, b]
        G[i, 0] = tmp[0]
        G[i, 1] = tmp[1]
        G[i, 2] = tmp[2]


@numba.njit(cache=True)
def _append_column_pair(G, n_rows, col, E_t):  # pragma: no cover - compiled
    """In place G[:n_rows, col:col+2] = G[:n_rows, 0:3] @ E_t (3 x 2)."""
    for i in range(n_rows):
        for b in range(2):
            G[i, col + b] = G[i, 0] * E_t[0, b] + G[i, 1] * E_t[1, b] + G[i, 2] * E_t[2, b]


def _sym(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + m.T)


class IncrementalState:
    """D (P, 3, 3), G (3P, 3 + 2M), H (3 + 2M, 3 + 2M) in growable buffers; ``order`` the landmark
    ids of the columns after the first three (insertion order)."""

    def __init__(self, pose_cov: np.ndarray, G: np.ndarray, H: np.ndarray, order: list[int]) -> None:
        n_poses, n_cols = pose_cov.shape[0], G.shape[1]
        cap_p, cap_c = max(64, 2 * n_poses), max(16, 2 * n_cols)
        self._D = np.zeros((cap_p, 3, 3))
        self._G = np.zeros((3 * cap_p, cap_c))
        self._H = np.zeros((cap_c, cap_c))
        self._D[:n_poses] = pose_cov
        self._G[:3 * n_poses, :n_cols] = G
        self._H[:n_cols, :n_cols] = H
        self.n_poses, self.n_cols = n_poses, n_cols
        self.order = list(order)
        self.version = 0
        self.steps_since_full = 0

    def copy(self) -> "IncrementalState":
        new = IncrementalState.__new__(IncrementalState)
        new.__dict__.update(self.__dict__)
        new._D, new._G, new._H = self._D.copy(), self._G.copy(), self._H.copy()
        new.order = list(self.order)
        return new

    # -- views ---------------------------------------------------------------------------------
    @property
    def D(self) -> np.ndarray:
        return self._D[:self.n_poses]

    @property
    def G(self) -> np.ndarray:
        return self._G[:3 * self.n_poses, :self.n_cols]

    @property
    def H(self) -> np.ndarray:
        return self._H[:self.n_cols, :self.n_cols]

    def _grow(self, n_poses: int, n_cols: int) -> None:
        cap_p, cap_c = self._D.shape[0], self._H.shape[0]
        if n_poses <= cap_p and n_cols <= cap_c:
            return
        new_p = cap_p if n_poses <= cap_p else 2 * n_poses
        new_c = cap_c if n_cols <= cap_c else 2 * n_cols
        D, G, H = np.zeros((new_p, 3, 3)), np.zeros((3 * new_p, new_c)), np.zeros((new_c, new_c))
        D[:self.n_poses] = self.D
        G[:3 * self.n_poses, :self.n_cols] = self.G
        H[:self.n_cols, :self.n_cols] = self.H
        self._D, self._G, self._H = D, G, H

    # -- updates ---------------------------------------------------------------------------------
    def add_pose(self, J0: np.ndarray, J1: np.ndarray) -> None:
        """A new last pose x_k tied to x_{k-1} (the current last pose) by a factor with whitened
        Jacobians J0 (on x_{k-1}) and J1 (on x_k), both 3 x 3."""
        J1_inv = np.linalg.inv(J1)
        F = -J1_inv @ J0
        p, n = self.n_poses, self.n_cols
        self._grow(p + 1, n)
        H = self._H
        skk = _sym(F @ H[0:3, 0:3] @ F.T + J1_inv @ J1_inv.T)
        _right_multiply_first3(self._G, 3 * p, np.ascontiguousarray(F.T))
        row = F @ H[0:3, :n]  # Cov(x_k, [x_{k-1}, L]); its first block is replaced below
        row[:, 0:3] = skk
        H[0:3, :n] = row
        H[:n, 0:3] = row.T
        self._G[3 * p:3 * p + 3, :n] = row
        self._D[p] = skk
        self.n_poses = p + 1
        self.version += 1

    def add_landmark(self, lid: int, Jx: np.ndarray, Jl: np.ndarray) -> None:
        """A landmark seen for the first time, from the last pose, by one factor with whitened
        Jacobians Jx (2 x 3, on x_last) and Jl (2 x 2)."""
        Jl_inv = np.linalg.inv(Jl)
        E = -Jl_inv @ Jx
        p, n = self.n_poses, self.n_cols
        self._grow(p, n + 2)
        H = self._H
        _append_column_pair(self._G, 3 * p, n, np.ascontiguousarray(E.T))
        cross = E @ H[0:3, :n]  # Cov(l, [x_last, L])
        sll = _sym(E @ H[0:3, 0:3] @ E.T + Jl_inv @ Jl_inv.T)
        H[n:n + 2, :n] = cross
        H[:n, n:n + 2] = cross.T
        H[n:n + 2, n:n + 2] = sll
        self.n_cols = n + 2
        self.order.append(int(lid))
        self.version += 1

    def update(self, s_cols: np.ndarray, A: np.ndarray) -> None:
        """Factors with whitened Jacobian A (r x |s|) on the columns s_cols of [x_last, L]."""
        s_cols = np.ascontiguousarray(s_cols, dtype=np.int64)
        n = self.n_cols
        H = self.H
        hs = H[s_cols]  # (|s|, n)
        V = A @ hs  # (r, n)
        M = np.eye(A.shape[0]) + V[:, s_cols] @ A.T
        K = np.linalg.inv(M)
        K = _sym(K)
        KV = K @ V
        _rank_update(self._G, self._D, self.n_poses, n, s_cols, np.ascontiguousarray(A.T), K, KV)
        H -= V.T @ KV
        H[:] = _sym(H)
        self.version += 1

    def column_of(self, lid: int) -> int:
        return 3 + 2 * self.order.index(lid)
