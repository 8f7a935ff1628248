"""The straight-line planner (docs/algorithm.md §6): turn towards the goal, then drive straight."""

from __future__ import annotations

import math

import numpy as np

from explore.config import Config

TWO_PI = 2 * math.pi


def shortest_turn(heading: float, target: float) -> float:
    """The turn in [-pi, pi] from heading to target, by the lab code's case analysis."""
    delta = (target % TWO_PI) - (heading % TWO_PI)
    if delta > math.pi:
        return -(TWO_PI - delta)
    if -math.pi < delta < 0:
        return delta
    if delta <= -math.pi:
        return TWO_PI + delta
    return delta


def plan(cfg: Config, pose: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Odometry commands (K, 3) from the estimated pose (3,) to the goal (2,), executed open loop.

    One rotation (two, pi and the remainder, when |turn| >= max_rotation), floor(d / max_t)
    translations of max_t and the remainder. With ``motion.emit_zero_steps`` (quirk Q15) the zero
    remainders are kept: each still costs a step and adds motion noise."""
    m = cfg.motion
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    gx, gy = float(goal[0]), float(goal[1])
    turn = shortest_turn(th, math.atan2(gy - y, gx - x))
    cmds: list[tuple[float, float, float]] = []
    n_rot = int(abs(turn) // m.max_rotation)
    cmds += [(0.0, 0.0, math.copysign(m.max_rotation, turn))] * n_rot
    rem = math.copysign(abs(turn) - n_rot * m.max_rotation, turn)
    if rem != 0.0 or m.emit_zero_steps:
        cmds.append((0.0, 0.0, rem))
    d = math.hypot(gx - x, gy - y)
    n_tr = int(d // m.max_translation)
    cmds += [(m.max_translation, 0.0, 0.0)] * n_tr
    rest = d - n_tr * m.max_translation
    if rest > 0.0 or m.emit_zero_steps:
        cmds.append((rest, 0.0, 0.0))
    return np.asarray(cmds, dtype=float).reshape(-1, 3)


def path_cost(cfg: Config, commands: np.ndarray) -> float:
    """D = sum sqrt(dx^2 + dy^2 + angle_weight * dtheta^2) over the commands (docs/algorithm.md §4.2)."""
    c = np.asarray(commands, dtype=float).reshape(-1, 3)
    return float(np.sqrt(c[:, 0] ** 2 + c[:, 1] ** 2 + cfg.em.angle_weight * c[:, 2] ** 2).sum())
