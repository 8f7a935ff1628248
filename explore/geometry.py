"""SE(2) helpers and the grid shared by the occupancy map, the virtual map and the frontiers."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from explore.config import Config, grid_cells_per_side

TWO_PI = 2.0 * math.pi


def wrap(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (angle + math.pi) % TWO_PI - math.pi


def compose(pose: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """SE(2) composition pose (+) delta, both (..., 3) arrays (x, y, theta); theta wrapped."""
    x, y, t = pose[..., 0], pose[..., 1], pose[..., 2]
    dx, dy, dt = delta[..., 0], delta[..., 1], delta[..., 2]
    c, s = np.cos(t), np.sin(t)
    out = np.empty(np.broadcast_shapes(pose.shape, delta.shape))
    out[..., 0] = x + c * dx - s * dy
    out[..., 1] = y + s * dx + c * dy
    out[..., 2] = wrap(t + dt)
    return out


def bearing_range(pose: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free bearing (wrapped to [-pi, pi)) and range from pose (3,) to points (N, 2)."""
    d = points - pose[:2]
    return np.asarray(wrap(np.arctan2(d[:, 1], d[:, 0]) - pose[2])), np.hypot(d[:, 0], d[:, 1])


@dataclass(frozen=True)
class Grid:
    """The square grid over the extended map M = [-L/2 - m, L/2 + m]^2 (docs/algorithm.md §1.1).

    Cells are row-major, the row index is the y index; cell (i, j) has its centre at
    (min + (j + 0.5) res, min + (i + 0.5) res).
    """

    map_size: float
    border: float
    resolution: float

    @classmethod
    def from_config(cls, cfg: Config) -> Grid:
        return cls(cfg.world.map_size, cfg.world.border, cfg.map.resolution)

    @property
    def min_xy(self) -> float:
        return -self.map_size / 2 - self.border

    @property
    def n(self) -> int:
        """Cells per side."""
        return grid_cells_per_side(self.map_size, self.border, self.resolution)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.n, self.n)

    @property
    def size(self) -> int:
        return self.n * self.n

    @cached_property
    def axis(self) -> np.ndarray:
        """Cell-centre coordinates along one axis, (n,)."""
        return self.min_xy + (np.arange(self.n) + 0.5) * self.resolution

    @cached_property
    def centres(self) -> np.ndarray:
        """Cell centres, (n*n, 2) in row-major order."""
        xx, yy = np.meshgrid(self.axis, self.axis)
        return np.stack([xx.ravel(), yy.ravel()], axis=1)

    @cached_property
    def inner_mask(self) -> np.ndarray:
        """Cells whose centre lies inside E (inclusive bounds), (n*n,) bool."""
        half = self.map_size / 2 + 1e-9
        c = self.centres
        return (np.abs(c[:, 0]) <= half) & (np.abs(c[:, 1]) <= half)

    @cached_property
    def n_inner(self) -> int:
        return int(self.inner_mask.sum())

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """Flat index of the cell holding each point (..., 2), clamped to the grid."""
        ij = np.floor((np.asarray(xy) - self.min_xy) / self.resolution).astype(np.int64)
        ij = np.clip(ij, 0, self.n - 1)
        return ij[..., 1] * self.n + ij[..., 0]

    def inside(self, xy: np.ndarray) -> np.ndarray:
        """Whether points (..., 2) lie inside the extended map."""
        lo, hi = self.min_xy, self.min_xy + self.n * self.resolution
        xy = np.asarray(xy)
        return (xy[..., 0] >= lo) & (xy[..., 0] < hi) & (xy[..., 1] >= lo) & (xy[..., 1] < hi)

    def stencil(self, radius: float) -> np.ndarray:
        """Cell offsets (k, 2) as (di, dj) of every cell whose centre can lie within radius of a
        point in the centre cell."""
        res = self.resolution
        r = int(math.ceil(radius / res)) + 1
        d = np.arange(-r, r + 1)
        di, dj = np.meshgrid(d, d, indexing="ij")
        # the nearest point of the centre cell (side res, centred on 0) to the offset cell's centre;
        # the slack covers the round-off of the cell a point is placed in
        gap = np.hypot(np.maximum(np.abs(dj) * res - 0.5 * res, 0.0), np.maximum(np.abs(di) * res - 0.5 * res, 0.0))
        keep = gap <= radius + 1e-6 * res
        return np.stack([di[keep], dj[keep]], axis=1)
