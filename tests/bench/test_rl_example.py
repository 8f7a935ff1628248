"""examples/rl-policy: the numpy policy equals the torch network it was trained as, on a real
observation of the Gymnasium environment, and a short training run writes weights the plugin loads."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from explore.config import make_config
from explore.gym_env import FrontiersEnv

SRC = Path(__file__).resolve().parents[2] / "examples/rl-policy/src"


@pytest.fixture(scope="module")
def rl():
    sys.path.insert(0, str(SRC))
    import explore_bench_rl
    import explore_bench_rl.train

    yield explore_bench_rl
    sys.path.remove(str(SRC))


def test_numpy_logits_equal_the_torch_network_on_an_observation(rl):
    env = FrontiersEnv(map_size=40, config={"termination": {"max_steps": 30}})
    env.reset(seed=2)
    env.step(0)
    f = rl.candidate_features(env.inputs)
    assert f.shape == (int(env.action_masks().sum()), 25)
    net = rl.train.Net(16, torch.Generator().manual_seed(1), f.mean(0), f.std(0) + 1.0)
    with torch.no_grad():
        expect = net(torch.as_tensor(f)).numpy()
    np.testing.assert_allclose(rl.logits(net.export(), f), expect, rtol=1e-5, atol=1e-6)


def test_a_short_training_writes_weights_the_plugin_decides_with(rl, tmp_path):
    out = tmp_path / "w.npz"
    stats = rl.train.train(1.0, out, map_size=30, batch=1, max_steps=15, log=lambda s: None)
    assert stats["episodes"] >= 1
    pol = rl.make_policy(make_config("paper", 30), np.random.default_rng(0), weights=str(out))
    env = FrontiersEnv(map_size=30, config={"termination": {"max_steps": 15}})
    env.reset(seed=0)
    d = pol.decide(env.state)
    assert 0 <= d.choice < len(env.state.candidates)
    assert d.extras["probability"].shape == (len(env.state.candidates),)
    with pytest.raises(ValueError, match="rl takes weights"):
        rl.make_policy(make_config("paper", 30), np.random.default_rng(0), bogus=1)


def test_a_fixed_number_of_updates_gives_the_same_weights_twice(rl, tmp_path):
    for name in ("a.npz", "b.npz"):
        rl.train.train(0.0, tmp_path / name, map_size=30, batch=1, max_steps=12, updates=2, log=lambda s: None)
    a, b = rl.load(tmp_path / "a.npz"), rl.load(tmp_path / "b.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a)
