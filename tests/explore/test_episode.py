"""Whole trials: termination, pairing (common random numbers) and determinism."""

import dataclasses

import numpy as np
import pytest

from explore.config import make_config
from explore.episode import run_episode, run_trial, start_trial
from explore.registry import make_policy
from explore.seeds import TrialSeeds


class Collect:
    def __init__(self):
        self.start, self.steps, self.decisions, self.summary = None, [], [], None

    def on_start(self, s):
        self.start = s

    def on_step(self, r):
        self.steps.append(r)

    def on_decision(self, r):
        self.decisions.append(r)

    def on_end(self, s):
        self.summary = s


def run(profile, policy, trial=0, root=0, size=40):
    obs = Collect()
    summary = run_trial(make_config(profile, size), root, trial, policy, obs)
    return summary, obs


@pytest.mark.parametrize("profile", ["paper", "lab"])
@pytest.mark.parametrize("policy", ["nearest", "random"])
def test_baseline_trial_runs_to_85_percent(profile, policy):
    summary, obs = run(profile, policy)
    assert summary.reason == "explored"
    assert summary.final.explored > 0.85
    assert summary.steps == obs.steps[-1].step == len(obs.steps)
    assert summary.decisions == len(obs.decisions) > 5
    assert [r.phase for r in obs.steps[:4]] == ["scan"] * 4
    assert all(d.time_s >= 0 and 0 <= d.choice < len(d.candidates) for d in obs.decisions)
    assert summary.distance == pytest.approx(obs.steps[-1].metrics.distance)


def test_policies_are_paired_on_world_start_and_first_scan():
    (_, a), (_, b) = run("paper", "nearest", trial=4), run("paper", "random", trial=4)
    assert np.array_equal(a.start.world.landmarks, b.start.world.landmarks)
    assert np.array_equal(a.start.world.start, b.start.world.start)
    assert a.start.world_attempt == b.start.world_attempt
    for ra, rb in zip(a.steps[:4], b.steps[:4]):
        assert np.array_equal(ra.true_pose, rb.true_pose)
        assert np.array_equal(ra.poses, rb.poses)
        assert np.array_equal(ra.landmarks, rb.landmarks)
        assert ra.metrics == rb.metrics
    # common random numbers: same command at the same step gives the same true motion
    first = a.decisions[0].commands[0]
    sa = start_trial(make_config("paper", 40), TrialSeeds(0, 40, 4))[0]
    sb = start_trial(make_config("paper", 40), TrialSeeds(0, 40, 4))[0]
    sa.step(first, "policy", 0)
    sb.step(first, "policy", 0)
    assert np.array_equal(sa.sim.pose, sb.sim.pose)
    assert np.array_equal(sa.slam.poses, sb.slam.poses)


def test_same_seeds_give_identical_records_twice():
    (s1, a), (s2, b) = run("paper", "random", trial=2), run("paper", "random", trial=2)
    assert dataclasses.replace(s1, wall_time_s=0) == dataclasses.replace(s2, wall_time_s=0)
    assert len(a.steps) == len(b.steps)
    for ra, rb in zip(a.steps, b.steps):
        assert ra.metrics == rb.metrics and np.array_equal(ra.poses, rb.poses)
    for da, db in zip(a.decisions, b.decisions):
        assert da.choice == db.choice and np.array_equal(da.scores, db.scores)


def test_different_trials_differ_and_policy_streams_are_separate():
    seeds = TrialSeeds(0, 40, 0)
    assert seeds.policy_rng("random").random() != seeds.policy_rng("nearest").random()
    w0 = start_trial(make_config(), TrialSeeds(0, 40, 0))[0].world
    w1 = start_trial(make_config(), TrialSeeds(0, 40, 1))[0].world
    assert not np.array_equal(w0.landmarks, w1.landmarks)


def test_step_cap_terminates():
    cfg = make_config()
    cfg = dataclasses.replace(cfg, termination=dataclasses.replace(cfg.termination, max_steps=30))
    seeds = TrialSeeds(0, 40, 0)
    summary = run_episode(cfg, seeds, make_policy("nearest", cfg, seeds.policy_rng("nearest")))
    assert summary.reason == "max_steps" and summary.steps == 30


def test_unknown_policy():
    with pytest.raises(ValueError, match="unknown policy 'bogus'"):
        run("paper", "bogus")


class _Spy:
    """Nearest frontier that remembers whether it was handed the simulator."""

    name = "spy"

    def __init__(self, uses_simulator):
        if uses_simulator is not None:
            self.uses_simulator = uses_simulator
        self.seen = []

    def decide(self, state):
        from explore.policies import Decision

        self.seen.append(state.simulator)
        return Decision(0, np.zeros(len(state.candidates)), state.candidates.positions[0].copy())


@pytest.mark.parametrize("opt_in", [None, False, True])
def test_only_a_policy_that_opts_in_sees_the_simulator(opt_in):
    cfg = make_config("paper", 40)
    spy = _Spy(opt_in)
    cfg = dataclasses.replace(cfg, termination=dataclasses.replace(cfg.termination, max_steps=12))
    run_episode(cfg, TrialSeeds(0, 40.0, 0), spy)
    assert spy.seen
    if opt_in:
        assert all(s is not None and hasattr(s, "pose") for s in spy.seen)
    else:
        assert all(s is None for s in spy.seen)


def test_em_opts_in_only_in_oracle_mode_and_takes_its_own_em_fields():
    cfg = make_config("paper", 40)
    rng = np.random.default_rng(0)
    assert not getattr(make_policy("em", cfg, rng), "uses_simulator", False)
    assert make_policy("em", cfg, rng, mode="oracle").uses_simulator
    assert make_policy("em", make_config("lab", 40), rng).uses_simulator
    em = make_policy("em", cfg, rng, alpha_start=3)
    assert em.cfg.em.alpha_start == 3.0 and cfg.em.alpha_start == 5.0
    with pytest.raises(ValueError, match="unknown config key 'em.alpha'"):
        make_policy("em", cfg, rng, alpha=3)


def test_oracle_em_without_the_simulator_says_why():
    from explore.em import em_rewards
    from explore.policies import DecisionState

    cfg = make_config("lab", 40)
    state, _, _ = start_trial(cfg, TrialSeeds(0, 40.0, 0))
    ds = DecisionState(cfg, state.grid, state.steps, state.slam, state.marginals, state.vmap, state.candidates())
    with pytest.raises(ValueError, match="uses_simulator"):
        em_rewards(ds)
