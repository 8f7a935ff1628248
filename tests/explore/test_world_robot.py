import math

import numpy as np

from explore.config import make_config
from explore.geometry import compose
from explore.robot import Simulator
from explore.world import make_world


def test_landmarks_inside_and_outside_keepout(rng):
    cfg = make_config("paper", 60)
    w = make_world(cfg, rng, np.random.default_rng(1))
    assert w.landmarks.shape == (18, 2)
    assert np.all(np.abs(w.landmarks) <= 30)
    assert np.all(np.hypot(*(w.landmarks - w.start[:2]).T) >= 2.0)


def test_start_rule_integers_in_range():
    cfg = make_config("paper", 40)
    starts = np.array([make_world(cfg, np.random.default_rng(0), np.random.default_rng(s)).start for s in range(200)])
    assert np.all(starts[:, :2] == np.round(starts[:, :2]))
    assert starts[:, :2].min() >= -20 and starts[:, :2].max() <= 19
    deg = np.degrees(starts[:, 2]) % 360
    assert np.allclose(deg, np.round(deg))


def test_same_generators_same_world():
    cfg = make_config("paper", 40)
    a = make_world(cfg, np.random.default_rng(5), np.random.default_rng(6))
    b = make_world(cfg, np.random.default_rng(5), np.random.default_rng(6))
    assert np.array_equal(a.landmarks, b.landmarks) and np.array_equal(a.start, b.start)


def test_motion_noise_is_applied_after_the_command_in_the_body_frame():
    cfg = make_config("paper", 40)
    w = make_world(cfg, np.random.default_rng(0), np.random.default_rng(0))
    sim = Simulator(cfg, w, np.random.default_rng(9), np.random.default_rng(0))
    start = sim.pose.copy()
    u = np.array([2.0, 0.0, 0.3])
    sim.move(u)
    noise = np.random.default_rng(9).standard_normal(3) * [0.1, 0.1, math.radians(0.2)]
    assert np.allclose(sim.pose, compose(compose(start, u), noise))


def test_sensor_limits_and_ids():
    cfg = make_config("paper", 40)
    w = make_world(cfg, np.random.default_rng(3), np.random.default_rng(3))
    sim = Simulator(cfg, w, np.random.default_rng(0), np.random.default_rng(1))
    for _ in range(30):
        sim.move(np.array([1.5, 0.0, 0.4]))
        m = sim.sense()
        d = np.hypot(*(w.landmarks[m.ids] - sim.pose[:2]).T)
        assert np.all(d < 5.0 + 0.2)
        assert np.all(np.abs(m.range - d) < 0.2)
        assert np.all((m.range > 0.1) & (m.range < 5.0) & (np.abs(m.bearing) < math.radians(179.9)))


def test_fixed_draws_per_step_keep_noise_streams_aligned():
    """Common random numbers: the streams advance the same whatever is in range."""
    cfg = make_config("paper", 40)
    w = make_world(cfg, np.random.default_rng(3), np.random.default_rng(3))
    a = Simulator(cfg, w, np.random.default_rng(0), np.random.default_rng(1))
    b = Simulator(cfg, w, np.random.default_rng(0), np.random.default_rng(1))
    for _ in range(5):
        a.move(np.array([2.0, 0, 0]))
        a.sense()
        b.move(np.array([0.0, 0, 1.0]))
        b.sense()
    assert a.motion_rng.bit_generator.state == b.motion_rng.bit_generator.state
    assert a.sensor_rng.bit_generator.state == b.sensor_rng.bit_generator.state
