"""Issue 27, input faults: config values that used to hang a trial, fail every trial or give
nonsense are refused before anything is written (one line, exit 2), through the real CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.bench.harness_helpers import invoke


def _assert_one_line_refusal(run, *needles: str) -> None:
    assert run.exit_code == 2, (run.exit_code, run.stdout, run.stderr)
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1, run.stderr
    assert lines[0].startswith("explore-bench: error: "), lines[0]
    for n in needles:
        assert n in lines[0], lines[0]
    assert run.stdout == ""


def _nothing_written(out: Path) -> bool:
    return not out.exists() or not any(out.iterdir())


@pytest.mark.parametrize("assignment, needles", [
    # case 2: a keep-out past half the diagonal looped at step 0 forever; half the side is the bound
    ("world.landmark_keepout=44", ["world.landmark_keepout must be in [0, 20]", "central start"]),
    ("world.landmark_keepout=20.5", ["world.landmark_keepout must be in [0, 20]"]),
    # case 3
    ("motion.max_rotation=-1", ["motion.max_rotation must be a positive number, got -1"]),
    ("motion.max_rotation=0", ["motion.max_rotation must be a positive number, got 0"]),
    # case 6
    ("termination.max_world_attempts=0", ["termination.max_world_attempts must be >= 1"]),
    ("motion.initial_scan=[]", ["motion.initial_scan must hold at least one step"]),
    ("motion.prior_sigmas=[0,0,0]", ["motion.prior_sigmas[0] must be a positive number"]),
    ("motion.prior_sigmas=[0.05,0.05,0]", ["motion.prior_sigmas[2] must be a positive number"]),
    ("sensor.bearing_limit=0", ["sensor.bearing_limit must be in"]),
    ("sensor.bearing_limit=4", ["sensor.bearing_limit must be in", "3.14159"]),
    ("map.explored_low=0.7", ["map.explored_high must be in [0.7, 1]"]),
    ("em.alpha_start=1e308", ["em.alpha_start must be in [-1e+06, 1e+06]"]),
    ("em.alpha_end=-1e308", ["em.alpha_end must be in [-1e+06, 1e+06]"]),
    ("em.angle_weight=-1", ["em.angle_weight must be in [0, 1e+06]"]),
    ("sensor.max_range=1e6", ["sensor.max_range 1e+06 is longer than the grid's diagonal"]),
    ("world.border=1e6", ["cells, more than the 1,000,000 allowed"]),
    ("map.resolution=0.01", ["has 27,040,000 cells, more than the 1,000,000 allowed"]),
])
def test_impossible_config_values_are_one_line_and_write_nothing(tmp_path, assignment, needles):
    out = tmp_path / "out"
    run = invoke("run", "--trials", "1", "--policies", "nearest", "--out", str(out), "--set", assignment)
    _assert_one_line_refusal(run, "invalid configuration", *needles)
    assert _nothing_written(out)


def test_the_same_values_from_a_config_file_and_a_policy_argument(tmp_path):
    out = tmp_path / "out"
    path = tmp_path / "c.toml"
    path.write_text("[world]\nlandmark_keepout = 44.0\n")
    run = invoke("run", "--trials", "1", "--policies", "nearest", "--out", str(out), "--config", str(path))
    _assert_one_line_refusal(run, "--config", "world.landmark_keepout must be in [0, 20]")
    run = invoke("run", "--trials", "1", "--policies", "em", "--out", str(out), "--policy-arg", "em.alpha_start=1e308")
    _assert_one_line_refusal(run, "policy 'em' cannot run", "em.alpha_start must be in")
    assert _nothing_written(out)


def test_the_bounds_let_every_shipped_profile_and_map_size_through():
    from explore.config import MAX_GRID_CELLS, make_config
    from explore.geometry import Grid

    for profile in ("paper", "lab"):
        for size in (15.0, 40.0, 100.0, 1000.0):  # 15 m: the smallest with a landmark
            grid = Grid.from_config(make_config(profile, size))
            assert grid.size <= MAX_GRID_CELLS


def test_the_keepout_bound_always_leaves_room_for_landmarks():
    """At the bound (half the side), with the start where the keep-out covers most (the centre) and
    at a corner, the landmarks are drawn (the rejection loop ends)."""
    import dataclasses

    import numpy as np

    from explore.config import make_config
    from explore.world import draw_landmarks

    cfg = make_config("paper", 40)
    cfg = dataclasses.replace(cfg, world=dataclasses.replace(cfg.world, landmark_keepout=20.0))
    for start in (np.zeros(2), np.array([20.0, 20.0])):
        lm = draw_landmarks(cfg, start, np.random.default_rng(0))
        assert lm.shape == (cfg.world.n_landmarks, 2)
        assert (np.hypot(*(lm - start).T) >= 20.0).all()


def test_config_dev_zero_is_refused_after_a_bounded_read(tmp_path):
    """case 14: ``--config /dev/zero`` was read without end."""
    out = tmp_path / "out"
    run = invoke("run", "--trials", "1", "--out", str(out), "--config", "/dev/zero")
    _assert_one_line_refusal(run, "--config /dev/zero is larger than 1024 KiB")
    big = tmp_path / "big.toml"
    big.write_text("[sensor]\n" + "# padding\n" * 200_000)
    run = invoke("run", "--trials", "1", "--out", str(out), "--config", str(big))
    _assert_one_line_refusal(run, "is larger than 1024 KiB")
    assert _nothing_written(out)
