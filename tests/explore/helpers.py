"""Helpers of the science tests (imported by package path: ``from tests.explore.helpers import ...``)."""

from __future__ import annotations

from explore.planner import plan


def advance(state, n_decisions: int) -> None:
    """Drive a trial state by nearest-frontier decisions (no policy object needed)."""
    for _ in range(n_decisions):
        cands = state.candidates()
        if len(cands) == 0 or state.done_reason():
            return
        for u in plan(state.cfg, state.slam.pose, cands.positions[0]):
            state.step(u, "policy", 0)
