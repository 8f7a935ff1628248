"""Per-step metrics (docs/algorithm.md §10; exact definitions in docs/metrics.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from explore.config import Config
from explore.geometry import Grid

HALF_LN2 = 0.5 * math.log(2.0)


@dataclass(frozen=True)
class StepMetrics:
    distance: float
    explored: float
    map_entropy: float
    map_entropy_true: float
    landmark_error: float
    landmark_uncertainty: float
    max_pose_uncertainty: float
    n_landmarks_mapped: int
    trajectory_error: float  # ATE: RMSE of the online position estimates so far (docs/metrics.md)


def map_entropy_lab(grid: Grid, prob: np.ndarray) -> float:
    """The lab code's map entropy: -sum p ln p over all cells, minus (1/2 ln 2) per border cell."""
    p = np.clip(prob, 1e-300, 1.0)
    return float(-(p * np.log(p)).sum() - HALF_LN2 * (grid.size - grid.n_inner))


def map_entropy_binary(grid: Grid, prob: np.ndarray) -> float:
    """Binary entropy in nats, summed over inner cells."""
    p = np.clip(prob[grid.inner_mask], 1e-15, 1 - 1e-15)
    return float(-(p * np.log(p) + (1 - p) * np.log1p(-p)).sum())


def landmark_error(cfg: Config, true_landmarks: np.ndarray, ids: np.ndarray, est: np.ndarray) -> float:
    """Mean over all N true landmarks of the estimate error; an unmapped landmark costs sigma0 m."""
    n = true_landmarks.shape[0]
    err = np.hypot(*(true_landmarks[ids] - est).T).sum() if ids.size else 0.0
    return float((err + cfg.map.sigma0 * (n - ids.size)) / n)


def landmark_uncertainty(cfg: Config, n_true: int, landmark_cov: np.ndarray) -> float:
    """Mean over all N true landmarks of tr(Sigma_l); an unmapped landmark counts 2 sigma0^2."""
    tr = np.trace(landmark_cov, axis1=1, axis2=2).sum() if landmark_cov.shape[0] else 0.0
    return float((tr + 2 * cfg.map.sigma0 ** 2 * (n_true - landmark_cov.shape[0])) / n_true)


def max_pose_uncertainty(pose_cov: np.ndarray) -> float:
    """max over the whole trajectory of tr(Sigma_x) (m^2 + rad^2, quirk Q18)."""
    return float(np.trace(pose_cov, axis1=1, axis2=2).max())
