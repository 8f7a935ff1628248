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


def test_override_sets_typed_fields_and_keeps_the_rest():
    from explore.config import override

    base = make_config("paper", 40)
    cfg = override(base, {"sensor": {"max_range": 8}, "world": {"landmark_density": 0.01}, "em": {"mode": "oracle"},
                    "motion": {"prior_sigmas": [0.1, 0.1, 0.01]}, "termination": {"max_steps": 10}})
    assert cfg.sensor.max_range == 8.0 and isinstance(cfg.sensor.max_range, float)
    assert cfg.world.n_landmarks == 16 and cfg.em.mode == "oracle"
    assert cfg.motion.prior_sigmas == (0.1, 0.1, 0.01) and cfg.termination.max_steps == 10
    assert cfg.world.map_size == 40 and cfg.sensor.sigma_range == base.sensor.sigma_range
    assert override(base, {"world": {"start_pose": [1, 2, 0.5]}}).world.start_pose == (1.0, 2.0, 0.5)
    assert override(base, {"graph": {"weights": "none"}}).graph.weights is None


@pytest.mark.parametrize("changes,message", [
    ({"sensors": {"max_range": 8}}, "unknown config section 'sensors'"),
    ({"sensor": {"range": 8}}, "unknown config key 'sensor.range'"),
    ({"sensor": {"max_range": "far"}}, "sensor.max_range must be a finite number"),
    ({"sensor": {"max_range": True}}, "sensor.max_range must be a finite number"),
    ({"sensor": {"max_range": -1}}, "sensor.max_range must be a positive number"),
    ({"termination": {"max_steps": 2.5}}, "termination.max_steps must be an integer"),
    ({"em": {"mode": "psychic"}}, "em.mode must be one of belief, oracle"),
    ({"motion": {"emit_zero_steps": 1}}, "motion.emit_zero_steps must be true or false"),
    ({"motion": {"prior_sigmas": [1, 2]}}, "motion.prior_sigmas must have 3 items"),
    ({"world": {"map_size": 60}}, "world.map_size cannot be set here"),
    ({"sensor": 8}, "config section 'sensor' must be a table"),
])
def test_override_names_the_bad_key(changes, message):
    from explore.config import override

    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
        override(make_config("paper", 40), changes)
