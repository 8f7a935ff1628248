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
pose's 3x3 marginal D, the covariance G = [Gx | GL] of every pose with [x_last, every landmark]
(kept as two arrays so that a step without re-observations touches only the 3P x 3 part) and the
joint covariance H of [x_last, every landmark]. A step costs O(P (3 + 2M) r) for r measurement rows,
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
def _rank_update(Gx, GL, D, n_poses, n_l, s_idx, At, K, KV):  # pragma: no cover - compiled  # noqa: C901 (a compiled kernel: splitting it costs speed)
    """In place, for every pose i, with G = [Gx | GL] (columns [x_last, landmarks]):
    U_i = G[3i:3i+3, s_idx] @ At (3 x r), G[3i:3i+3] -= U_i @ KV, D[i] -= U_i @ K @ U_i^T."""
    ns, r = At.shape
    u = np.empty((3, r))
    uk = np.empty((3, r))
    for i in range(n_poses):
        base = 3 * i
        for a in range(3):
            for c in range(r):
                u[a, c] = 0.0
            for q in range(ns):
                col = s_idx[q]
                g = Gx[base + a, col] if col < 3 else GL[base + a, col - 3]
                for c in range(r):
                    u[a, c] += g * At[q, c]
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
            for c in range(r):
                coef = u[a, c]
                for j in range(3):
                    Gx[row, j] -= coef * KV[c, j]
                for j in range(n_l):
                    GL[row, j] -= coef * KV[c, 3 + j]


def _sym(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + m.T)


class IncrementalState:
    """D (P, 3, 3); G = [Gx | GL], Gx (3P, 3) the covariance of every pose with x_last and GL
    (3P, 2M) with every landmark; H (3 + 2M, 3 + 2M) the joint covariance of [x_last, landmarks];
    ``order`` the landmark ids of the landmark columns (insertion order). Growable buffers."""

    def __init__(self, n_poses: int, n_landmarks: int) -> None:
        """Zeroed arrays for ``n_poses`` poses and ``n_landmarks`` landmarks (fill the views)."""
        self.n_poses, self.n_l = n_poses, 2 * n_landmarks
        self._alloc(max(64, 2 * n_poses), max(16, 2 * self.n_l))
        self.order: list[int] = []
        self.version = 0
        self.steps_since_full = 0

    def _alloc(self, cap_p: int, cap_l: int) -> None:
        self._D = np.zeros((cap_p, 3, 3))
        self._Gx = np.zeros((3 * cap_p, 3))
        self._GL = np.zeros((3 * cap_p, cap_l))
        self._H = np.zeros((3 + cap_l, 3 + cap_l))

    def _resize(self, cap_p: int, cap_l: int) -> None:
        D, Gx, GL, H = self.D, self.Gx, self.GL, self.H
        self._alloc(cap_p, cap_l)
        self.D[:], self.Gx[:], self.GL[:], self.H[:] = D, Gx, GL, H

    @classmethod
    def from_arrays(cls, pose_cov: np.ndarray, G: np.ndarray, H: np.ndarray, order: list[int]) -> IncrementalState:
        """From D (P, 3, 3), G (3P, 3 + 2M), H and the landmark ids of G's landmark columns."""
        new = cls(pose_cov.shape[0], len(order))
        new.D[:], new.Gx[:], new.GL[:], new.H[:] = pose_cov, G[:, :3], G[:, 3:], H
        new.order = [int(j) for j in order]
        return new

    def copy(self) -> IncrementalState:
        """An independent copy, with room for the next few hundred poses."""
        new = IncrementalState.__new__(IncrementalState)
        new.__dict__.update(self.__dict__)
        new._alloc(self.n_poses + max(64, self.n_poses // 4), self.n_l + 16)
        new.D[:], new.Gx[:], new.GL[:], new.H[:] = self.D, self.Gx, self.GL, self.H
        new.order = list(self.order)
        return new

    # -- views ---------------------------------------------------------------------------------
    @property
    def D(self) -> np.ndarray:
        return self._D[:self.n_poses]

    @property
    def Gx(self) -> np.ndarray:
        return self._Gx[:3 * self.n_poses]

    @property
    def GL(self) -> np.ndarray:
        return self._GL[:3 * self.n_poses, :self.n_l]

    @property
    def H(self) -> np.ndarray:
        return self._H[:3 + self.n_l, :3 + self.n_l]

    def G_columns(self, cols: np.ndarray) -> np.ndarray:
        """Columns ``cols`` of G = [Gx | GL] (a new array)."""
        cols = np.asarray(cols)
        out = np.empty((3 * self.n_poses, cols.size))
        x = cols < 3
        out[:, x] = self.Gx[:, cols[x]]
        out[:, ~x] = self.GL[:, cols[~x] - 3]
        return out

    def fits(self, n_poses: int, n_landmarks: int) -> bool:
        """Whether the buffers hold ``n_poses`` poses and ``n_landmarks`` landmarks."""
        return n_poses <= self._D.shape[0] and 2 * n_landmarks <= self._GL.shape[1]

    def _grow(self, n_poses: int, n_l: int) -> None:
        cap_p, cap_l = self._D.shape[0], self._GL.shape[1]
        if n_poses > cap_p or n_l > cap_l:
            self._resize(cap_p if n_poses <= cap_p else 2 * n_poses, cap_l if n_l <= cap_l else 2 * n_l)

    # -- updates ---------------------------------------------------------------------------------
    def add_pose(self, J0: np.ndarray, J1: np.ndarray) -> None:
        """A new last pose x_k tied to x_{k-1} (the current last pose) by a factor with whitened
        Jacobians J0 (on x_{k-1}) and J1 (on x_k), both 3 x 3."""
        J1_inv = np.linalg.inv(J1)
        F = -J1_inv @ J0
        p = self.n_poses
        self._grow(p + 1, self.n_l)
        H = self.H
        skk = _sym(F @ H[0:3, 0:3] @ F.T + J1_inv @ J1_inv.T)
        gx = self.Gx
        gx[:] = gx @ F.T
        row = F @ H[0:3]  # Cov(x_k, [x_{k-1}, L]); its first block is replaced below
        row[:, 0:3] = skk
        H[0:3] = row
        H[:, 0:3] = row.T
        self.n_poses = p + 1
        self.Gx[3 * p:] = skk
        self.GL[3 * p:] = row[:, 3:]
        self.D[p] = skk
        self.version += 1

    def add_landmark(self, lid: int, Jx: np.ndarray, Jl: np.ndarray) -> None:
        """A landmark seen for the first time, from the last pose, by one factor with whitened
        Jacobians Jx (2 x 3, on x_last) and Jl (2 x 2)."""
        Jl_inv = np.linalg.inv(Jl)
        E = -Jl_inv @ Jx
        n = 3 + self.n_l
        self._grow(self.n_poses, self.n_l + 2)
        H0 = self.H
        cross = E @ H0[0:3]  # Cov(l, [x_last, L])
        sll = _sym(E @ H0[0:3, 0:3] @ E.T + Jl_inv @ Jl_inv.T)
        self.n_l += 2
        self.GL[:, -2:] = self.Gx @ E.T
        H = self.H
        H[n:n + 2, :n] = cross
        H[:n, n:n + 2] = cross.T
        H[n:n + 2, n:n + 2] = sll
        self.order.append(int(lid))
        self.version += 1

    def update(self, s_cols: np.ndarray, A: np.ndarray) -> None:
        """Factors with whitened Jacobian A (r x |s|) on the columns s_cols of [x_last, L]."""
        s_cols = np.ascontiguousarray(s_cols, dtype=np.int64)
        H = self.H
        V = A @ H[s_cols]  # (r, n)
        K = _sym(np.linalg.inv(np.eye(A.shape[0]) + V[:, s_cols] @ A.T))
        KV = K @ V
        _rank_update(self._Gx, self._GL, self._D, self.n_poses, self.n_l, s_cols, np.ascontiguousarray(A.T), K, KV)
        H -= V.T @ KV
        H[:] = _sym(H)
        self.version += 1

    def column_of(self, lid: int) -> int:
        return 3 + 2 * self.order.index(lid)
