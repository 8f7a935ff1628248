"""Ground truth robot: noisy body-frame motion and range-bearing sensing (docs/algorithm.md §1.4-1.5).

Common random numbers: every step draws a fixed number of normals from each stream (3 for motion,
2 per true landmark for sensing) whatever the robot does, so two policies on the same seeds see
the same noise at the same step index for the same landmark.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explore.config import Config
from explore.geometry import bearing_range, compose
from explore.world import World


@dataclass(frozen=True)
class Measurements:
    """One scan. ids (k,) int landmark ids (known data association), bearing (k,) rad, range (k,) m."""

    ids: np.ndarray
    bearing: np.ndarray
    range: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])


class Simulator:
    """The true robot in the true world. Owns the motion and sensor noise generators."""

    def __init__(
        self,
        cfg: Config,
        world: World,
        motion_rng: np.random.Generator,
        sensor_rng: np.random.Generator,
    ) -> None:
        self.cfg = cfg
        self.world = world
        self.pose = world.start.astype(float).copy()
        self.motion_rng = motion_rng
        self.sensor_rng = sensor_rng
        m = cfg.motion
        self._motion_sigma = np.array([m.sigma_xy, m.sigma_xy, m.sigma_theta])
        s = cfg.sensor
        self._sensor_sigma = np.array([s.sigma_bearing, s.sigma_range])

    def move(self, u: np.ndarray) -> None:
        """x <- x (+) u (+) w, w ~ N(0, Q) in the new body frame (the noise is not scaled by |u|)."""
        w = self.motion_rng.standard_normal(3) * self._motion_sigma
        self.pose = compose(compose(self.pose, np.asarray(u, dtype=float)), w)

    def sense(self) -> Measurements:
        """Noisy bearing and range of every landmark whose true distance is below max range; the
        limits are then applied to the noisy values."""
        s = self.cfg.sensor
        noise = self.sensor_rng.standard_normal((self.world.n_landmarks, 2)) * self._sensor_sigma
        b, r = bearing_range(self.pose, self.world.landmarks)
        near = r < s.max_range
        bn = b + noise[:, 0]
        rn = r + noise[:, 1]
        ok = near & (np.abs(bn) < s.bearing_limit) & (rn > s.min_range) & (rn < s.max_range)
        ids = np.flatnonzero(ok)
        return Measurements(ids, bn[ids], rn[ids])
