"""Train the ``rl`` policy: REINFORCE with a masked softmax over the frontier candidates, in
explore-bench's Gymnasium environment (``explore_bench/Frontiers-v0``), on the training seed tree.

``python -m explore_bench_rl.train --seconds 240 --out policy.npz`` (options: ``--help``;
``--updates N`` trains exactly N updates: the same seed gives the same weights, tested). Each
update runs ``--batch`` episodes of at most ``--max-steps`` steps (100: the start of a 40 m trial,
which takes about 170; trials 0, 1, 2, ... of root ``--seed`` in the *train* domain, never an
evaluation world), samples an action per decision from softmax(logits) over the
candidates the action mask allows, and steps the policy gradient of the discounted return-to-go
minus the batch's mean at that decision index, divided by the batch's standard deviation, with an
entropy bonus. The input standardisation comes from the first batch (nearest-frontier rollouts).
Randomness: one numpy Generator and one torch Generator from ``--seed``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn

import explore.gym_env  # noqa: F401  (registers explore_bench/Frontiers-v0)
from explore.gym_env import ENV_ID
from explore_bench_rl import FEATURES, LAYERS, NEAREST, WEIGHTS, candidate_features

N_IN = 16 + 9


class Net(nn.Module):
    def __init__(self, hidden: int, gen: torch.Generator, mean: np.ndarray, std: np.ndarray,
                 prior: float = 3.0) -> None:
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(N_IN, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 1)
        for lin in (self.l1, self.l2, self.l3):
            bound = 1.0 / np.sqrt(lin.in_features)
            with torch.no_grad():
                lin.weight.uniform_(-bound, bound, generator=gen)
                lin.bias.zero_()
        with torch.no_grad():
            self.l3.weight.mul_(0.1)
        self.prior = nn.Parameter(torch.tensor([prior]))
        self.register_buffer("mean", torch.as_tensor(mean))
        self.register_buffer("std", torch.as_tensor(std))

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        h = (feats - self.mean) / self.std
        h = torch.tanh(self.l2(torch.tanh(self.l1(h))))
        return self.l3(h).squeeze(-1) + self.prior * feats[:, NEAREST]

    def export(self) -> dict[str, np.ndarray]:
        ws = [self.l1.weight.T, self.l1.bias, self.l2.weight.T, self.l2.bias, self.l3.weight.T, self.l3.bias,
              self.prior]
        out = {k: w.detach().numpy().astype(np.float32) for k, w in zip(LAYERS, ws)}
        return {"mean": self.mean.numpy(), "std": self.std.numpy(), **out}


def rollout(env, seed: int, trial: int, choose) -> tuple[list[np.ndarray], list[int], list[float], dict]:
    """One episode: per decision the candidate features (K, N_IN), the action, the reward."""
    env.reset(seed=seed, options={"trial": trial})
    inner = env.unwrapped
    feats, actions, rewards = [], [], []
    while True:
        f = candidate_features(inner.inputs)
        a = choose(f)
        _, r, term, trunc, info = env.step(a)
        feats.append(f)
        actions.append(a)
        rewards.append(float(r))
        if term or trunc:
            return feats, actions, rewards, info


def returns_to_go(rewards: list[float], gamma: float) -> np.ndarray:
    out = np.zeros(len(rewards))
    acc = 0.0
    for i in range(len(rewards) - 1, -1, -1):
        acc = rewards[i] + gamma * acc
        out[i] = acc
    return out


def train(seconds: float, out: Path, *, seed: int = 0, map_size: float = 40.0, reward: str = "utility",
          batch: int = 4, lr: float = 1e-2, gamma: float = 0.95, entropy: float = 0.01, hidden: int = 32,
          prior: float = 1.5, updates: int | None = None,
          max_steps: int | None = 100, log=print) -> dict[str, float]:
    config = {"termination": {"max_steps": max_steps}} if max_steps else None
    env = gym.make(ENV_ID, map_size=map_size, reward=reward, config=config,  # the train domain
                   features=FEATURES)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    t0 = time.perf_counter()
    trial = 0
    first = []
    for _ in range(batch):  # the standardisation from nearest-frontier rollouts
        first.append(rollout(env, seed, trial, lambda f: 0))
        trial += 1
    allf = np.concatenate([f for ep in first for f in ep[0]])
    mean, std = allf.mean(0), allf.std(0)
    std = np.where(std > 1e-6, std, 1.0).astype(np.float32)
    net = Net(hidden, gen, mean.astype(np.float32), std, prior)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    nearest_return = float(np.mean([sum(ep[2]) for ep in first]))
    log(f"nearest-frontier return on {batch} train trials: {nearest_return:.1f}")

    def sample(f: np.ndarray) -> int:
        with torch.no_grad():
            z = net(torch.as_tensor(f)).numpy().astype(float)
        p = np.exp(z - z.max())
        return int(rng.choice(len(p), p=p / p.sum()))

    done, history = 0, []
    while (done < updates) if updates is not None else (done == 0 or time.perf_counter() - t0 < seconds):
        eps = []
        for _ in range(batch):
            eps.append(rollout(env, seed, trial, sample))
            trial += 1
        rets = [returns_to_go(ep[2], gamma) for ep in eps]
        depth = max(len(r) for r in rets)
        padded = np.full((len(rets), depth), np.nan)
        for i, r in enumerate(rets):
            padded[i, :len(r)] = r
        base = np.nanmean(padded, 0)  # the baseline: the batch's mean return-to-go at that decision
        scale = np.nanstd(padded) + 1e-8
        loss = torch.zeros(())
        n = 0
        for (feats, actions, _, _), r in zip(eps, rets):
            adv = (r - base[:len(r)]) / scale
            for f, a, g in zip(feats, actions, adv):
                logp = torch.log_softmax(net(torch.as_tensor(f)), 0)
                loss = loss - float(g) * logp[a] - entropy * -(logp.exp() * logp).sum()
                n += 1
        opt.zero_grad()
        (loss / n).backward()
        opt.step()
        done += 1
        mean_ret = float(np.mean([sum(ep[2]) for ep in eps]))
        history.append(mean_ret)
        log(f"update {done}: {trial} episodes, {time.perf_counter() - t0:.0f} s, mean return {mean_ret:.1f} "
            f"(nearest {nearest_return:.1f}), mean steps {np.mean([ep[3]['steps'] for ep in eps]):.0f}")
    np.savez(out, **net.export())
    log(f"wrote {out}: {done} updates, {trial} episodes in {time.perf_counter() - t0:.0f} s")
    return {"updates": done, "episodes": trial, "nearest_return": nearest_return,
            "last_return": history[-1] if history else float("nan")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m explore_bench_rl.train", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=240.0,
                   help="training wall time (the last update finishes; at least one update)")
    p.add_argument("--updates", type=int, default=None, help="exactly this many updates instead (reproducible)")
    p.add_argument("--out", type=Path, default=WEIGHTS, help="the .npz to write (default: the package's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--map-size", type=float, default=40.0)
    p.add_argument("--reward", default="utility")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--lr", type=float, default=1e-2)
    p.add_argument("--max-steps", type=int, default=100, help="the training episodes' step cap (the first 100 steps)")
    p.add_argument("--prior", type=float, default=1.5, help="the starting weight of the is_nearest input")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    train(a.seconds, a.out, seed=a.seed, map_size=a.map_size, reward=a.reward, batch=a.batch, lr=a.lr,
          max_steps=a.max_steps, prior=a.prior, updates=a.updates)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
