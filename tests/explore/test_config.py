import math

import pytest

from explore.config import LOGODDS_MAX_LAB_BUG, Config, WorldConfig, make_config


def test_paper_profile_constants():
    cfg = make_config("paper", 40)
    assert cfg.sensor.max_range == 5.0
    assert cfg.world.border == 6.0
    assert math.isclose(1 / (1 + math.exp(-cfg.map.logodds_max)), 0.95)
    assert cfg.em.mode == "belief" and cfg.em.reward_cells == "inner"
    assert cfg.graph.angle_feature == "absolute" and cfg.graph.self_loop_weight == 1.0
    assert cfg.world.n_landmarks == 8


def test_lab_profile_constants():
    cfg = make_config("lab", 100)
    assert cfg.sensor.max_range == 6.0
    assert cfg.world.border == 20.0
    assert cfg.map.logodds_max == LOGODDS_MAX_LAB_BUG
    assert math.isclose(1 / (1 + math.exp(-LOGODDS_MAX_LAB_BUG)), 0.6728, abs_tol=1e-4)
    assert cfg.em.mode == "oracle" and cfg.em.reward_cells == "all"
    assert cfg.graph.angle_feature == "relative" and cfg.graph.self_loop_weight == 2.0
    assert cfg.world.n_landmarks == 50


@pytest.mark.parametrize("size,n", [(40, 8), (60, 18), (80, 32), (100, 50)])
def test_landmark_counts(size, n):
    assert make_config("paper", size).world.n_landmarks == n


@pytest.mark.parametrize(
    "make,field",
    [
        (lambda: make_config("paper", 0), "map_size"),
        (lambda: make_config("paper", -5), "map_size"),
        (lambda: make_config("nope"), "profile"),
        (lambda: Config(world=WorldConfig(landmark_density=0.0001)), "landmark_density"),
        (lambda: Config(world=WorldConfig(start_pose=(30.0, 0.0, 0.0))), "start_pose"),
        (lambda: make_config("paper").with_map_size(float("nan")), "map_size"),
    ],
)
def test_bad_config_names_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_bad_sensor_and_resolution():
    import dataclasses

    cfg = make_config()
    with pytest.raises(ValueError, match="max_range"):
        dataclasses.replace(cfg, sensor=dataclasses.replace(cfg.sensor, max_range=0.0))
    with pytest.raises(ValueError, match="resolution"):
        dataclasses.replace(cfg, map=dataclasses.replace(cfg.map, resolution=-1.0))


def test_any_positive_size_grid():
    from explore.geometry import Grid

    for size in (15, 37.5, 40, 100):
        g = Grid.from_config(make_config("paper", size))
        assert g.n_inner > 0
        assert g.centres.shape == (g.n * g.n, 2)
