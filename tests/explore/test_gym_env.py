"""The Gymnasium environment (issue 24): the checker, the seed mapping onto run's trials, the mask,
the rewards, the vector env and the id's registration from a fresh interpreter."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from explore.em import utility
from explore.episode import Episode, run_trial
from explore.gnn import graph_inputs
from explore.graph import build_graph
from explore.gym_env import ENV_ID, MIN_METRES, FrontiersEnv, env_config
from explore.seeds import EVAL, TRAIN, TrialSeeds

SHORT = {"termination": {"max_steps": 40}}


def rollout(env, seed, trial, actions=None):
    obs, info = env.reset(seed=seed, options={"trial": trial})
    out = [(obs, info)]
    for i in range(1000):
        a = 0 if actions is None else actions[i % len(actions)]
        obs, r, term, trunc, info = env.step(a)
        out.append((obs, info))
        if term or trunc:
            return out, term, trunc
    raise AssertionError("no end")


def same_obs(a, b):
    return (np.array_equal(a["graph"].nodes, b["graph"].nodes) and np.array_equal(a["graph"].edges, b["graph"].edges)
            and np.array_equal(a["graph"].edge_links, b["graph"].edge_links)
            and np.array_equal(a["context"], b["context"]))


def test_check_env_passes():
    env = gym.make(ENV_ID, map_size=30, reward="entropy_per_m", config=SHORT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the unbounded Box features are warned about, by design
        check_env(env.unwrapped, skip_render_check=True)


def test_eval_domain_is_the_trial_run_runs_and_action_0_is_nearest():
    cfg = env_config("paper", 40)
    env = FrontiersEnv(map_size=40, domain="eval")
    steps, term, trunc = rollout(env, 5, 2)
    s = run_trial(cfg, 5, 2, "nearest")
    last = steps[-1][1]
    assert (last["steps"], last["decisions"], last["reason"]) == (s.steps, s.decisions, s.reason)
    assert last["distance"] == s.final.distance and last["max_pose_uncertainty"] == s.final.max_pose_uncertainty
    assert term == (s.reason != "max_steps") and trunc == (s.reason == "max_steps")
    # the first observation is the gnn policy's graph at the first decision of run's trial
    ep = Episode(cfg, TrialSeeds(5, 40, 2, EVAL), "x")
    ep.start()
    ds = ep.decision_state()
    gi = graph_inputs(build_graph(cfg, ds.grid, ds.slam, ds.marginals, ds.vmap, ds.candidates))
    first = steps[0][0]
    assert np.array_equal(first["graph"].nodes, gi.x) and np.array_equal(first["context"], gi.ctx)
    assert np.array_equal(env.episode.state.world.landmarks, ep.state.world.landmarks)


def test_same_seed_same_world_noise_and_observations_other_seeds_differ():
    env = FrontiersEnv(map_size=30, config=SHORT, simulator=True)
    a, _, _ = rollout(env, 11, 0, actions=[1, 0, 2])
    b, _, _ = rollout(env, 11, 0, actions=[1, 0, 2])
    assert len(a) == len(b)
    for (oa, ia), (ob, ib) in zip(a, b):
        assert same_obs(oa, ob)
        assert np.array_equal(ia["true_pose"], ib["true_pose"])  # the same motion noise
    assert np.array_equal(a[0][1]["true_landmarks"], b[0][1]["true_landmarks"])
    # the training domain by default, so never an evaluation world; another trial is another world
    assert env.seeds == TrialSeeds(11, 30, 0, TRAIN)
    c, _, _ = rollout(env, 11, 1)
    assert not np.array_equal(a[0][1]["true_landmarks"], c[0][1]["true_landmarks"])
    # reset() without a seed goes on with the next trial of the same root
    env.reset()
    assert env.seeds == TrialSeeds(11, 30, 2, TRAIN)


def test_mask_and_invalid_actions():
    env = FrontiersEnv(map_size=40, config=SHORT)
    obs, info = env.reset(seed=3)
    k = int(info["n_candidates"])
    mask = info["action_mask"]
    assert mask.shape == (env.action_space.n,) and mask.dtype == bool
    assert np.array_equal(mask, env.action_masks()) and mask.sum() == k and mask[:k].all()
    nodes = obs["graph"].nodes
    assert np.array_equal(np.flatnonzero(nodes[:, 2] == 1), np.arange(nodes.shape[0] - k, nodes.shape[0]))
    # an index outside the mask goes to the nearest frontier, and says so
    bad = int(np.flatnonzero(~mask)[0])
    ref = FrontiersEnv(map_size=40, config=SHORT)
    ref.reset(seed=3)
    o1, r1, *_, i1 = env.step(bad)
    o2, r2, *_, i2 = ref.step(0)
    assert not i1["action_valid"] and i2["action_valid"] and r1 == r2 and same_obs(o1, o2)


def test_rewards_follow_their_formulas_and_info_has_every_metric():
    env = FrontiersEnv(map_size=40, reward="utility", config=SHORT)
    _, info0 = env.reset(seed=1)
    ds = env.state
    u0, alpha0 = utility(env.cfg, ds.vmap)
    _, r, _, _, info = env.step(0)
    u1, _ = utility(env.cfg, env.episode.state.vmap)
    c = env.episode.commands[:info["steps_taken"]]
    cost = float(np.sqrt(c[:, 0] ** 2 + c[:, 1] ** 2 + env.cfg.em.angle_weight * c[:, 2] ** 2).sum())
    assert r == pytest.approx(u0 - u1 - alpha0 * cost, rel=1e-12)
    assert info["reward_explored"] == info["explored"] - info0["explored"]
    d = info["distance"] - info0["distance"]
    assert info["reward_entropy_per_m"] == pytest.approx(
        (info0["map_entropy_true"] - info["map_entropy_true"]) / max(d, MIN_METRES))
    for name in ("distance", "explored", "map_entropy", "map_entropy_true", "landmark_error",
                 "landmark_uncertainty", "max_pose_uncertainty", "n_landmarks_mapped", "trajectory_error"):
        assert name in info
    assert "true_pose" not in info and "true_landmarks" not in info  # no truth unless opted in
    em = FrontiersEnv(map_size=40, reward="em", config=SHORT)
    em.reset(seed=1)
    from explore.em import em_rewards
    expect = float(em_rewards(em.state).raw[0])
    assert em.step(0)[1] == expect
    with pytest.raises(ValueError, match="simulator=True"):
        FrontiersEnv(profile="lab", reward="em")
    with pytest.raises(ValueError, match="reward must be one of"):
        FrontiersEnv(reward="nope")


def test_step_cap_truncates():
    env = FrontiersEnv(map_size=40, config={"termination": {"max_steps": 12}})
    _, term, trunc = rollout(env, 0, 0)
    assert trunc and not term and env.episode.reason == "max_steps"


def make_short():
    return gym.make(ENV_ID, map_size=30, config={"termination": {"max_steps": 20}})


def test_async_vector_env_with_two_envs():
    envs = gym.vector.AsyncVectorEnv([make_short, make_short], shared_memory=False)
    try:
        obs, info = envs.reset(seed=[4, 5])
        assert len(obs["graph"]) == 2 and info["action_mask"].shape[0] == 2
        ends = 0
        for _ in range(12):
            obs, r, term, trunc, info = envs.step(np.zeros(2, dtype=np.int64))
            assert r.shape == (2,)
            ends += int(np.sum(term | trunc))
        assert ends >= 2  # both ran into the 20-step cap and were reset
    finally:
        envs.close()
    single = FrontiersEnv(map_size=30, config={"termination": {"max_steps": 20}})
    o, _ = single.reset(seed=5)
    o2, _ = make_short().reset(seed=5)
    assert same_obs(o, o2)


def test_make_from_a_fresh_interpreter_by_module_id():
    code = ("import gymnasium as gym\n"
            "env = gym.make('explore.gym_env:explore_bench/Frontiers-v0', profile='lab', map_size=40,\n"
            "               reward='explored')\n"
            "obs, info = env.reset(seed=0)\n"
            "print(env.unwrapped.cfg.profile, env.unwrapped.reward_name, int(info['n_candidates']) > 0)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["lab", "explored", "True"]
