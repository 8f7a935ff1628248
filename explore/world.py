"""The seeded world: bounds, landmarks and the start pose (docs/algorithm.md §1.1-1.3)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from explore.config import Config


@dataclass(frozen=True)
class World:
    """Ground truth of one trial.

    landmarks: (N, 2) true landmark positions inside E; id = row index.
    start: (3,) true start pose (x, y, theta).
    """

    map_size: float
    landmarks: np.ndarray
    start: np.ndarray

    @property
    def n_landmarks(self) -> int:
        return int(self.landmarks.shape[0])


def draw_start(cfg: Config, rng: np.random.Generator) -> np.ndarray:
    """The start rule (quirk Q14): integer x0, y0 in [-X/2, X/2), X = min(L/2 + margin, L);
    theta0 a whole degree in [0, 360). A fixed ``world.start_pose`` overrides it."""
    w = cfg.world
    if w.start_pose is not None:
        return np.asarray(w.start_pose, dtype=float)
    extent = int(min(w.map_size / 2 + w.start_margin, w.map_size))
    extent = max(extent, 1)
    x0 = float(rng.integers(extent)) - extent / 2
    y0 = float(rng.integers(extent)) - extent / 2
    th = math.radians(float(rng.integers(360)))
    th = (th + math.pi) % (2 * math.pi) - math.pi
    return np.array([x0, y0, th])


def draw_landmarks(cfg: Config, start_xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """N = int(L^2 density) uniform points in E, rejecting any within the keep-out of the start
    (``explore.config.validate`` bounds the keep-out so that a fifth of E stays open)."""
    w = cfg.world
    n, half = w.n_landmarks, w.map_size / 2
    out = np.empty((0, 2))
    while out.shape[0] < n:
        batch = rng.uniform(-half, half, size=(2 * n, 2))
        keep = np.hypot(*(batch - start_xy).T) >= w.landmark_keepout
        out = np.concatenate([out, batch[keep]])
    return out[:n]


def make_world(cfg: Config, world_rng: np.random.Generator, start_rng: np.random.Generator) -> World:
    start = draw_start(cfg, start_rng)
    return World(cfg.world.map_size, draw_landmarks(cfg, start[:2], world_rng), start)
