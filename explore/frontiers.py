"""Frontier cells and the reduced candidate set (docs/algorithm.md §5)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explore.config import Config
from explore.geometry import Grid


@dataclass(frozen=True)
class Candidates:
    """The reduced action set.

    cells (K,) flat cell index of each candidate; positions (K, 2) cell centres. Candidate 0 is the
    frontier nearest the robot. landmark_candidate (M,) is, for each mapped landmark (in id order),
    the index of the candidate nearest to it. all_cells (F,) every frontier cell inside E.
    """

    cells: np.ndarray
    positions: np.ndarray
    landmark_candidate: np.ndarray
    all_cells: np.ndarray

    def __len__(self) -> int:
        return int(self.cells.shape[0])


def frontier_cells(cfg: Config, grid: Grid, prob: np.ndarray) -> np.ndarray:
    """Flat indices (F,) of free cells inside E with >= 2 unknown cells in their 3x3 window."""
    f = cfg.frontier
    P = prob.reshape(grid.shape)
    unknown = np.pad((P > f.unknown_low) & (P < f.unknown_high), 1).astype(np.int8)
    n = grid.n
    count = sum(unknown[1 + di:1 + di + n, 1 + dj:1 + dj + n] for di in (-1, 0, 1) for dj in (-1, 0, 1))
    is_frontier = (P < f.free_below) & (count >= f.min_unknown_neighbours)
    return np.flatnonzero(is_frontier.ravel() & grid.inner_mask)


def _nearest(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Index of the nearest target (T, 2) to each point (N, 2); ties go to the lowest index."""
    d2 = ((points[:, None, :] - targets[None, :, :]) ** 2).sum(-1)
    return np.argmin(d2, axis=1)


def candidates(cfg: Config, grid: Grid, prob: np.ndarray, robot_xy: np.ndarray,
               landmarks: np.ndarray) -> Candidates:
    """Frontier nearest the robot (candidate 0), then the frontier nearest each mapped landmark
    (M, 2) in id order, deduplicated. Empty when there is no frontier cell."""
    cells = frontier_cells(cfg, grid, prob)
    if cells.size == 0:
        e = np.empty(0, dtype=np.int64)
        return Candidates(e, np.empty((0, 2)), np.full(landmarks.shape[0], -1, dtype=np.int64), e)
    centres = grid.centres[cells]
    points = np.concatenate([np.asarray(robot_xy, dtype=float).reshape(1, 2), landmarks.reshape(-1, 2)])
    nearest = cells[_nearest(points, centres)]
    chosen: list[int] = []
    index_of: dict[int, int] = {}
    for c in nearest.tolist():
        if c not in index_of:
            index_of[c] = len(chosen)
            chosen.append(c)
    cand = np.asarray(chosen, dtype=np.int64)
    lm_cand = np.asarray([index_of[c] for c in nearest[1:].tolist()], dtype=np.int64)
    return Candidates(cand, grid.centres[cand], lm_cand, cells)
