"""The learned-policy kit (issue 23): a third learned model needs its own module and one
registration (``explore.registry.register_learned``), nothing else. Here a tiny real torch model
(one linear layer on the five node features of the frontiers) is registered in the test; then
``train --model tiny`` makes its weights, ``run`` runs it with ``--weights``, the runner's learned
list, ``train``'s model check and ``timing``'s decision split see it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from typer.testing import CliRunner

from bench.cli import app
from bench.learn.dataset import DatasetSpec, generate, load_dataset
from bench.learn.requests import TrainRequest, models
from bench.learn.train import Trainer
from explore.config import make_config
from explore.learned import GraphPolicy, LearnedModel, shipped_weights
from explore.registry import learned_model, learned_names, policy_names, register_learned, trainer_names, unregister
from explore.weights import load_state, pack, unpack
from tests.bench.harness_helpers import invoke

FORMAT = "explore-bench-tiny/1"


class Tiny(nn.Module):
    """A logit per node: one linear layer on the node features."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        self.lin = nn.Linear(5, 1)
        with torch.no_grad():
            gen = torch.Generator().manual_seed(seed)
            self.lin.weight.uniform_(-1, 1, generator=gen)
            self.lin.bias.zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.lin(x).squeeze(-1)


def load(path: Path, cfg=None) -> tuple[Tiny, dict]:
    meta, state, p = unpack(path, FORMAT, "Tiny")
    model = Tiny()
    load_state(model, state, "Tiny", p)
    return model, meta


class Scorer:
    """The numpy shortcut: the frontier rows only."""

    def __init__(self, model: Tiny, cfg) -> None:
        self.w = model.lin.weight.detach().numpy().reshape(-1).astype(np.float64)
        self.b = float(model.lin.bias.detach()[0])

    def __call__(self, g) -> np.ndarray:
        return g.features[g.frontier_nodes].astype(np.float64) @ self.w + self.b


def reference(model: Tiny, cfg, g) -> np.ndarray:
    """The torch forward on every node, read at the frontiers."""
    with torch.no_grad():
        return model(torch.as_tensor(g.features, dtype=torch.float32)).numpy()[g.frontier_nodes]


def fit(request: TrainRequest, progress) -> dict:
    """Fit the logits to the EM labels (binary cross-entropy) with the gcn schedule's lr, steps and seed."""
    tc = request.gcn
    _, per_map = load_dataset(request.data)
    samples = [s for m in per_map for s in m]
    x = torch.as_tensor(np.concatenate([s.graph.features[s.graph.frontier_nodes] for s in samples]),
                        dtype=torch.float32)
    y = torch.as_tensor(np.concatenate([s.labels for s in samples]), dtype=torch.float32)
    model = Tiny(tc.seed)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr)
    losses = []
    for step in range(tc.epochs_per_round):
        opt.zero_grad()
        loss = nn.functional.binary_cross_entropy_with_logits(model(x), y)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress("training", step + 1, tc.epochs_per_round, f"loss {losses[-1]:.4f}")
    request.out.parent.mkdir(parents=True, exist_ok=True)
    card = {"model": "tiny", "decisions": len(samples), "losses": losses}
    pack(FORMAT, {"card": card}, model.state_dict(), request.out)
    return card


KIT = LearnedModel("tiny", "Tiny", load, Scorer, output="score", reference=reference, reference_label="torch")
TRAINER = Trainer(fit, schedule="gcn", lines=lambda card, out, work: [f"tiny: {card['decisions']} decisions, "
                                                                       f"weights {out}"])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    models_dir = tmp_path_factory.mktemp("models")
    register_learned("tiny", dataclasses.replace(KIT, models_dir=models_dir), TRAINER)
    data = tmp_path_factory.mktemp("ds")
    generate(data, 2, DatasetSpec(map_size=20.0, seed=5))
    yield data
    unregister("tiny")


def test_the_registry_lists_what_the_entry_says(tiny):
    assert "tiny" in policy_names() and learned_names()[:2] == ["gcn", "gnn"] and learned_names()[-1] == "tiny"
    assert trainer_names() == learned_names() and models() == trainer_names()
    assert shipped_weights("tiny", "paper") == learned_model("tiny").models_dir / "tiny_paper.pt"
    assert shipped_weights("gcn", "lab").name == "gcn_lab.pt"
    with pytest.raises(ValueError, match="not a learned policy"):
        learned_model("nearest")


def test_train_makes_its_weights_and_run_and_timing_use_them(tiny, tmp_path):
    weights = tmp_path / "tiny.pt"
    res = CliRunner().invoke(app, ["train", str(tiny), "--model", "tiny", "--weights", str(weights), "--epochs", "30",
                                   "--lr", "0.05"])
    assert res.exit_code == 0, res.output
    assert f"weights {weights}" in res.stdout
    model, meta = load(weights)
    assert len(meta["card"]["losses"]) == 30 and meta["card"]["losses"][-1] < meta["card"]["losses"][0]
    # the policy: its scorer is the torch forward at the frontiers, its choice the arg-max
    cfg = make_config("paper", 20)
    pol = GraphPolicy.of(learned_model("tiny"))(cfg, np.random.default_rng(0), weights)
    _, per_map = load_dataset(tiny)
    for s in per_map[0]:
        np.testing.assert_allclose(pol.score_graph(s.graph), reference(model, cfg, s.graph), rtol=1e-5, atol=1e-5)
    # run: --weights fits the learned policy (the serial executor runs the trials in this process)
    run = invoke("run", "--policies", "tiny,nearest", "--map-sizes", "20", "--trials", "1", "--no-record",
                 "--executor", "serial", "--weights", str(weights), "--out", str(tmp_path / "out"), "--name", "t")
    assert run.exit_code == 0, run.stderr
    manifest = json.loads((run.path / "manifest.json").read_text())
    assert set(manifest["request"]["policies"]) == {"nearest", "tiny"}
    assert [e["status"] for e in manifest["trials"]] == ["done", "done"]
    # timing's decision split: the model's own scorer beside its reference
    from bench.tools.requests import TimingRequest
    from bench.tools.timing import time_core

    lines: list[str] = []
    time_core(TimingRequest(decisions=(("tiny", (20.0,)),), gcn_trials=1, weights=weights), echo=lines.append)
    text = "\n".join(lines)
    assert text.startswith("tiny decisions:") and "| torch ms |" in text and "| 20 m |" in text


def test_train_model_choices_come_from_the_registry(tiny, tmp_path):
    res = CliRunner().invoke(app, ["train", str(tiny), "--model", "nope", "--weights", str(tmp_path / "w.pt")])
    assert res.exit_code == 2 and "--model must be gcn or gnn or tiny, got 'nope'" in res.stderr
    assert not (tmp_path / "w.pt").exists()
