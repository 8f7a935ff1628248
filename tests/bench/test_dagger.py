"""DAgger training of the gnn on a real tiny dataset: rounds, resume, reproducibility, measures, CLI."""

import json
import math
import re
import shutil
import signal
from dataclasses import asdict, replace

import numpy as np
import pytest

from bench.errors import UsageError
from bench.learn.dagger import (
    VALIDATION_SEED,
    DaggerConfig,
    card_markdown,
    decision_measures,
    rollouts,
    train_gnn,
)
from bench.learn.dataset import DatasetSpec, generate, map_path
from bench.parse import parse_sizes
from explore.config import make_config
from explore.gcn import Sample
from explore.gnn import FEATURE_NAMES, FEATURE_SET, INPUT_BOUNDS, GnnTrainConfig, load_weights

TC = GnnTrainConfig(hidden=8, epochs=2, epochs_warm=1, batch_decisions=16, seed=2)
DC = DaggerConfig(rounds=2, maps_per_round=1, beta=0.5, heldout_fraction=0.3)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger")
    data = root / "ds"
    generate(data, 3, DatasetSpec(map_size=20.0, seed=3))
    out = root / "w" / "gnn.pt"
    card = train_gnn(data, out, TC, DC)
    return data, out, card


def test_rounds_write_weights_card_and_rollouts(tiny):
    _, out, card = tiny
    work = out.parent / "gnn.dagger"
    assert [p.name for p in sorted(work.glob("model_*.pt"))] == ["model_0.pt", "model_1.pt", "model_2.pt"]
    assert [r["beta"] for r in card["dagger"]["rounds_detail"]] == [0.5, 0.0]
    for k in (1, 2):
        assert map_path(work / f"round_{k}", k * 100_000).is_file()
    assert card["dataset"]["train_maps"] == 2 and card["dataset"]["heldout_maps"] == 1
    g = card["heldout"]["gnn"]
    for key in ("teacher_states", "own_states"):
        assert g[key]["decisions"] > 0 and 0 <= g[key]["top1_label_rate"] <= 1 and g[key]["mean_regret"] >= 0
    assert "teacher_states" in card["heldout"]["gcn"]  # the shipped paper gcn judged on the same maps
    md = out.with_suffix(".card.md").read_text()
    assert "gnn, own states" in md and "critical recall" in md
    _, meta = load_weights(out, make_config("paper", 20))
    assert meta["card"]["dagger"]["rounds"] == 2 and meta["hidden"] == 8
    assert f"every decision by 1 + 10 × (r_max − r_nearest) / {card['reward_scale']:.3g}" in md
    plain = {**card, "schedule": {**card["schedule"], "stake_weight": 0.0}}
    assert "r_nearest" not in card_markdown(plain, "x.pt")  # no stake weight, no stake sentence
    # the card declares the input set, each input's bounds and the ranges met in training
    inputs = card["inputs"]
    assert inputs["feature_set"] == FEATURE_SET == meta["feature_set"]
    assert inputs["bounds"] == {n: list(INPUT_BOUNDS[n]) for part in FEATURE_NAMES[FEATURE_SET] for n in part}
    assert "age_bounded" in inputs["bounds"] and "age_fraction" not in inputs["bounds"]
    assert list(inputs["ranges_by_map_size"]) == ["20"]
    for name, (lo, hi) in inputs["ranges_by_map_size"]["20"].items():
        assert INPUT_BOUNDS[name][0] <= lo <= hi <= INPUT_BOUNDS[name][1], name
    assert card["selection"]["validation_seed"] == VALIDATION_SEED == 1000
    assert "| age_bounded | [0, 1] |" in md and "root seed 1000" in md


def test_training_resumes_and_is_reproducible(tiny, tmp_path):
    data, out, _ = tiny
    work = out.parent / "gnn.dagger"
    stamps = {p.name: p.stat().st_mtime_ns for p in work.rglob("*") if p.is_file() and p.suffix in (".pt", ".npz")}
    (work / "model_2.pt").unlink()  # as if interrupted after round 2's rollouts
    train_gnn(data, out, TC, DC)
    after = {p.name: p.stat().st_mtime_ns for p in work.rglob("*") if p.is_file() and p.suffix in (".pt", ".npz")}
    assert {k: v for k, v in after.items() if k != "model_2.pt"} == {k: v for k, v in stamps.items()
                                                                     if k != "model_2.pt"}
    fresh = tmp_path / "again.pt"
    train_gnn(data, fresh, TC, DC)
    a, _ = load_weights(out)
    b, _ = load_weights(fresh)
    for x, y in zip(a.state_dict().values(), b.state_dict().values()):
        assert np.array_equal(x.numpy(), y.numpy())
    with pytest.raises(ValueError, match="other settings"):
        train_gnn(data, out, GnnTrainConfig(hidden=8, epochs=3, epochs_warm=1, batch_decisions=16, seed=2), DC)
    # the learning-rate schedule is part of the settings; the constant rate (lr_decay 1, the default)
    # is left out of spec.json, so work folders made before the option resume
    assert "lr_decay" not in json.loads((work / "spec.json").read_text())["train"]
    with pytest.raises(ValueError, match="other settings"):
        train_gnn(data, out, replace(TC, lr_decay=0.1), DC)
    assert json.loads((work / "spec.json").read_text())["train"]["stake_weight"] == 10.0  # the default
    with pytest.raises(ValueError, match="other settings"):
        train_gnn(data, out, replace(TC, stake_weight=2.0), DC)


def test_a_distance_term_is_learned_recorded_and_kept_apart_in_the_work_folder(tiny, tmp_path):
    """--distance-term: the weight per 10 m moves from its start in training, the card and the weight
    file carry it, and the work folder records it (a folder without it is refused by a run with it)."""
    from explore.gnn import TRAVEL_RAW_INIT

    data, out, _ = tiny
    tc = replace(TC, distance_term=True)
    new = tmp_path / "term.pt"
    card = train_gnn(data, new, tc, DC)
    start = math.log1p(math.exp(TRAVEL_RAW_INIT))
    assert card["travel_weight"] > 0 and card["travel_weight"] != pytest.approx(start, abs=1e-4)
    model, meta = load_weights(new, make_config("paper", 20))
    assert meta["distance_term"] is True and model.travel_weight == card["travel_weight"]
    assert f"less a learned {card['travel_weight']:.3g} per 10 m" in new.with_suffix(".card.md").read_text()
    assert json.loads((tmp_path / "term.dagger" / "spec.json").read_text())["train"]["distance_term"] is True
    assert "distance_term" not in json.loads((out.parent / "gnn.dagger" / "spec.json").read_text())["train"]
    shutil.copytree(out.parent / "gnn.dagger", tmp_path / "other.dagger")
    with pytest.raises(ValueError, match="other settings"):
        train_gnn(data, tmp_path / "other.pt", tc, DC)
    # a floor: the weight stays above it, the card says so, and the work folder records it
    fl = replace(tc, distance_floor=2.0)
    fcard = train_gnn(data, tmp_path / "floor.pt", fl, DC)
    assert fcard["travel_weight"] > 2.0 and fcard["schedule"]["distance_floor"] == 2.0
    assert load_weights(tmp_path / "floor.pt", make_config("paper", 20))[0].travel_weight == fcard["travel_weight"]
    assert "(at least 2) per 10 m" in (tmp_path / "floor.card.md").read_text()
    assert json.loads((tmp_path / "floor.dagger" / "spec.json").read_text())["train"]["distance_floor"] == 2.0
    assert "distance_floor" not in json.loads((tmp_path / "term.dagger" / "spec.json").read_text())["train"]


def test_a_regret_term_changes_the_fit_and_is_recorded(tiny, tmp_path):
    """--regret-weight: the weights differ from the run without it, the card and its text say so, the
    work folder records it, and a folder made without it is left out of the spec as before."""
    data, out, _ = tiny
    card = train_gnn(data, tmp_path / "regret.pt", replace(TC, regret_weight=1.0), DC)
    assert card["schedule"]["regret_weight"] == 1.0
    assert "plus 1 × the expected regret of the softmax" in (tmp_path / "regret.card.md").read_text()
    assert json.loads((tmp_path / "regret.dagger" / "spec.json").read_text())["train"]["regret_weight"] == 1.0
    assert "regret_weight" not in json.loads((out.parent / "gnn.dagger" / "spec.json").read_text())["train"]
    cfg = make_config("paper", 20)
    a, b = load_weights(tmp_path / "regret.pt", cfg)[0], load_weights(out, cfg)[0]
    assert any(not np.array_equal(x.numpy(), y.numpy())
               for x, y in zip(a.state_dict().values(), b.state_dict().values()))


def test_rollout_folder_refuses_another_learner(tiny, tmp_path):
    data, out, _ = tiny
    meta = json.loads((data / "dataset.json").read_text())
    work = out.parent / "gnn.dagger"
    with pytest.raises(ValueError, match="another learner"):
        rollouts(work / "round_1", [100_000], meta, "gnn", work / "model_1.pt", 0.5)


def test_rollouts_give_the_same_samples_on_every_executor(tiny, tmp_path):
    """DAgger rollouts choose their executor (``DaggerConfig.executor``); the local pool of two
    workers gives the maps that one process gives, bit for bit."""
    from bench.requests import ExecutorRequest

    data, out, _ = tiny
    meta = json.loads((data / "dataset.json").read_text())
    model = out.parent / "gnn.dagger" / "model_1.pt"
    idx = [7 * 100_000, 7 * 100_000 + 1]
    a = rollouts(tmp_path / "serial", idx, meta, "gnn", model, 0.5)
    b = rollouts(tmp_path / "local", idx, meta, "gnn", model, 0.5, ExecutorRequest("local", 2))
    assert [len(m) for m in a] == [len(m) for m in b] and sum(len(m) for m in a) > 0
    for x, y in zip((s for m in a for s in m), (s for m in b for s in m)):
        np.testing.assert_array_equal(x.graph.features, y.graph.features)
        np.testing.assert_array_equal(x.rewards, y.rewards)
        np.testing.assert_array_equal(x.labels, y.labels)


def test_decision_measures_by_hand():
    from explore.graph import ExplorationGraph

    g = ExplorationGraph(np.zeros((3, 5), np.float32), np.zeros((0, 2), np.int64), np.zeros(0, np.float32),
                         np.arange(3), 0, 0)
    s = [Sample(g, np.array([0.0, 10.0, 4.0]), np.array([0, 1, 0], np.int8)),  # critical: nearest rejected
         Sample(g, np.array([5.0, 1.0, 0.0]), np.array([1, 0, 0], np.int8))]
    m = decision_measures(s, lambda graph: 1)
    assert m["top1_label_rate"] == 0.5 and m["mean_regret"] == pytest.approx((0 + 4) / 2)
    assert m["critical_decisions"] == 1 and m["critical_recall"] == 1.0
    assert m["mean_normalised_regret"] == pytest.approx((0 + 0.8) / 2)
    near = decision_measures(s, lambda graph: 0)
    assert near["critical_recall"] == 0.0 and near["top1_label_rate"] == 0.5
    rand = decision_measures(s, None)
    assert rand["top1_label_rate"] == pytest.approx((1 / 3 + 1 / 3) / 2)


def test_decision_weights_by_hand():
    from explore.gnn import decision_weights, reward_scale
    from explore.graph import ExplorationGraph

    g = ExplorationGraph(np.zeros((3, 5), np.float32), np.zeros((0, 2), np.int64), np.zeros(0, np.float32),
                         np.arange(3), 0, 0)
    s = [Sample(g, np.array([0.0, 10.0, 4.0]), np.array([0, 1, 0], np.int8)),  # critical, nearest loses 10
         Sample(g, np.array([5.0, 1.0, 0.0]), np.array([1, 0, 0], np.int8)),  # nearest is best
         Sample(g, np.array([2.0, 1.0, 0.0]), np.array([1, 0, 0], np.int8))]
    assert reward_scale(s) == 5.0  # the median of the spans 10, 5, 2
    assert decision_weights(s, GnnTrainConfig(stake_weight=0.0), 5.0) is None  # every weight 1
    assert decision_weights(s, GnnTrainConfig(critical_weight=3.0, stake_weight=0.0), 5.0) == [3.0, 1.0, 1.0]
    assert decision_weights(s, GnnTrainConfig(stake_weight=0.5), 5.0) == [2.0, 1.0, 1.0]
    assert decision_weights(s, GnnTrainConfig(stake_weight=0.5, critical_weight=3.0), 5.0) == [6.0, 1.0, 1.0]
    # size balance: weights 2, 1, 1 with the first decision of 40 m and the others of 80 m; W = 4, k = 2,
    # so each size sums to 2: 2 * 4 / (2 * 2) = 2, and 1 * 4 / (2 * 2) = 1 for each 80 m decision
    bal = GnnTrainConfig(stake_weight=0.5, size_balance=True)
    assert decision_weights(s, bal, 5.0, [40.0, 80.0, 80.0]) == [2.0, 1.0, 1.0]
    # 40, 40, 80: the 40 m pair sums to 3 and is scaled by 4 / 6, the 80 m decision by 4 / 2
    assert decision_weights(s, bal, 5.0, [40.0, 40.0, 80.0]) == pytest.approx([4 / 3, 2 / 3, 2.0])
    assert sum(decision_weights(s, bal, 5.0, [40.0, 40.0, 80.0])) == pytest.approx(4.0)  # the sum is kept
    # one size, or no sizes given: the weights are those without the balance, bit for bit
    assert decision_weights(s, bal, 5.0, [40.0] * 3) == decision_weights(s, replace(bal, size_balance=False), 5.0)
    assert decision_weights(s, bal, 5.0) == [2.0, 1.0, 1.0]
    # balance alone (no critical or stake weight) still weighs the sizes alike
    only = GnnTrainConfig(stake_weight=0.0, size_balance=True)
    assert decision_weights(s, only, 5.0, [40.0, 40.0, 80.0]) == pytest.approx([0.75, 0.75, 1.5])
    with pytest.raises(ValueError, match="2 map sizes for 3 decisions"):
        decision_weights(s, bal, 5.0, [40.0, 80.0])


def test_cli_train_gnn_and_bad_weights(tiny, tmp_path):
    from typer.testing import CliRunner

    from bench.cli import app

    data, out, _ = tiny
    r = CliRunner()
    res = r.invoke(app, ["train", str(data), "--model", "gnn", "--out", str(out), "--hidden", "8", "--epochs", "2",
                         "--batch-graphs", "16", "--epochs-warm", "1", "--dagger-rounds", "2", "--dagger-maps", "1",
                         "--heldout", "0.3", "--workers", "1", "--seed", "2"])
    assert res.exit_code == 0, res.output
    assert "own states" in res.output
    card = json.loads(out.with_suffix(".card.json").read_text())  # what was not given comes from the configs
    assert card["schedule"] == asdict(replace(GnnTrainConfig(), hidden=8, epochs=2, batch_decisions=16, epochs_warm=1,
                                              seed=2))
    request = card["request"]  # the whole request is recorded, the executor of the rollouts with it
    # ... with the dataset and the weight file by name: their paths here are of this machine alone
    assert request["model"] == "gnn" and request["gnn"] == card["schedule"] and request["weights"] == out.name
    assert request["data"] == data.name
    assert request["dagger"]["executor"] == {"executor": None, "workers": 1, "address": None}
    assert {k: card["dagger"][k] for k in ("rounds", "maps_per_round", "beta", "heldout_fraction", "sizes")} == {
        "rounds": 2, "maps_per_round": 1, "beta": DaggerConfig().beta, "heldout_fraction": 0.3, "sizes": []}
    res = r.invoke(app, ["train", str(data), "--model", "nope"])
    assert res.exit_code == 2 and "--model" in res.stderr
    # a gnn file for the gcn, a gcn file for the gnn, and a paper file in a lab run: exit 2, one line
    from explore.gcn import shipped_weights

    for policy, weights, profile in (("gcn", out, "paper"), ("gnn", shipped_weights("paper"), "paper"),
                                     ("gnn", out, "lab")):
        res = r.invoke(app, ["run", "--trials", "1", "--policies", policy, "--weights", str(weights), "--profile",
                             profile, "--map-sizes", "20", "--out", str(tmp_path / "o"), "--name", "x",
                             "--executor", "serial"])
        assert res.exit_code == 2, res.output
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and "weights" in lines[0]
        assert not (tmp_path / "o" / "x").exists()


@pytest.mark.parametrize("profile", ["paper", "lab"])
def test_default_policies_include_both_learned_policies_under_either_profile(profile, tmp_path):
    from bench.requests import ExecutorRequest
    from bench.run_request import RunOptions
    from bench.runner import plan_run

    plan = plan_run(RunOptions(trials=1, profile=profile, out=tmp_path, name="x", executor=ExecutorRequest("serial")))
    assert {"nearest", "random", "em", "gcn", "gnn"} <= set(plan.request.policies)
    assert not [n for n in plan.notes if "skipping" in n]


def test_mixed_size_dagger_rolls_out_every_size_resumes_and_reproduces(tiny, tmp_path):
    """Issue 22, point 2, on a tiny run: rounds on the dataset's 20 m maps plus 30 m maps."""
    data, _, _ = tiny
    dc = replace(DC, sizes=parse_sizes("20,30:1", 1))
    assert dc.sizes == ((20.0, 1), (30.0, 1))
    out = tmp_path / "mixed" / "gnn.pt"
    card = train_gnn(data, out, TC, dc, chosen_on="a test")
    work = out.parent / "gnn.dagger"
    for k in (1, 2):
        assert map_path(work / f"round_{k}", k * 100_000).is_file()
        assert map_path(work / f"round_{k}_30m", k * 100_000).is_file()
        assert json.loads((work / f"round_{k}_30m" / "rollout.json").read_text())["map_size"] == 30.0
    sizes = [r["sizes"] for r in card["dagger"]["rounds_detail"]]
    assert [[p["map_size"] for p in s] for s in sizes] == [[20.0, 30.0], [20.0, 30.0]]
    assert all(p["decisions"] > 0 for s in sizes for p in s)
    assert card["dagger"]["total_decisions"] == card["dataset"]["train_decisions"] + sum(
        p["decisions"] for s in sizes for p in s)
    assert list(card["inputs"]["ranges_by_map_size"]) == ["20", "30"]
    assert card["selection"]["chosen_on"] == "a test"
    big = card["heldout"]["by_map_size"]["30"]  # the final gnn alone on a fresh 30 m map
    assert big["maps"] == 1 and big["gnn_own_states"]["decisions"] > 0
    assert map_path(work / "heldout_gnn_30m", 1_000_000_000).is_file()
    md = out.with_suffix(".card.md").read_text()
    assert "2 rounds × (1 maps of 20 m + 1 maps of 30 m)" in md and "| 20 m | 30 m |" in md
    assert "gnn, own states, 1 fresh 30 m maps" in md
    # resumable: a lost 30 m rollout and the last fit are redone, to the same weights
    first, _ = load_weights(out)
    map_path(work / "round_2_30m", 200_000).unlink()
    (work / "model_2.pt").unlink()
    train_gnn(data, out, TC, dc, chosen_on="a test")
    again, _ = load_weights(out)
    # bit-reproducible: a fresh folder gives the same weights
    fresh = tmp_path / "fresh" / "gnn.pt"
    train_gnn(data, fresh, TC, dc, chosen_on="a test")
    other, _ = load_weights(fresh)
    for a, b, c in zip(first.state_dict().values(), again.state_dict().values(), other.state_dict().values()):
        assert np.array_equal(a.numpy(), b.numpy()) and np.array_equal(a.numpy(), c.numpy())
    # the sizes are part of the settings: another mix does not resume this folder
    with pytest.raises(ValueError, match="other settings"):
        train_gnn(data, out, TC, replace(DC, sizes=((20.0, 1), (40.0, 1))))
    # a single size (the default) is left out of spec.json, so work folders made before resume
    assert "sizes" not in json.loads((tiny[1].parent / "gnn.dagger" / "spec.json").read_text())["dagger"]
    # --size-balance: the teacher fit (one size) is the same bit for bit, the rounds' fits weigh the
    # sizes alike and so give other weights; the card and the work folder say so
    assert "size_balance" not in json.loads((work / "spec.json").read_text())["train"]
    bal = tmp_path / "balanced" / "gnn.pt"
    bcard = train_gnn(data, bal, replace(TC, size_balance=True), dc, chosen_on="a test")
    assert json.loads((bal.parent / "gnn.dagger" / "spec.json").read_text())["train"]["size_balance"] is True
    assert bcard["schedule"]["size_balance"] is True
    assert "each map size's decisions weigh the same in all in every fit" in bal.with_suffix(".card.md").read_text()
    m0, _ = load_weights(work / "model_0.pt")
    b0, _ = load_weights(bal.parent / "gnn.dagger" / "model_0.pt")
    assert all(np.array_equal(a.numpy(), b.numpy()) for a, b in zip(m0.state_dict().values(), b0.state_dict().values()))
    balanced, _ = load_weights(bal)
    assert not all(np.array_equal(a.numpy(), b.numpy())
                   for a, b in zip(first.state_dict().values(), balanced.state_dict().values()))


@pytest.mark.parametrize("text, needle", [("40,x", "SIZE[:MAPS]"), ("40,60:0", "maps >= 1"), ("0", "> 0 metres"),
                                          ("40,40", "twice"), ("40:", "SIZE[:MAPS]")])
def test_dagger_sizes_refuse_bad_text(text, needle):
    """The text's form is parse_sizes' rule, the sizes' bounds DaggerConfig's: both one line."""
    assert parse_sizes("40,60:30,100:15", 100) == ((40.0, 100), (60.0, 30), (100.0, 15))
    with pytest.raises(UsageError, match=re.escape(needle)):
        DaggerConfig(sizes=parse_sizes(text, 100))


@pytest.mark.parametrize("option, value", [("--dagger-maps", "0"), ("--dagger-rounds", "-1"), ("--epochs-warm", "-1"),
                                           ("--beta", "1.5"), ("--tau", "0"), ("--critical-weight", "0"),
                                           ("--stake-weight", "-1"), ("--dagger-sizes", "40,x")])
def test_train_gnn_refuses_impossible_values_in_one_line(tiny, tmp_path, option, value):
    from typer.testing import CliRunner

    from bench.cli import app

    res = CliRunner().invoke(app, ["train", str(tiny[0]), "--model", "gnn", "--weights", str(tmp_path / "w" / "g.pt"),
                                   option, value])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and option in lines[0], lines
    assert not (tmp_path / "w").exists()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_an_interrupted_gnn_train_exits_with_its_signal_and_says_how_to_resume(tiny, tmp_path, sig):
    from tests.bench.test_dataset_training import _start_train, _wait_until_training, stop_and_check

    out = tmp_path / "g.pt"
    proc = _start_train([str(tiny[0]), "--model", "gnn", "--weights", str(out), "--hidden", "8", "--epochs", "100000",
                         "--dagger-rounds", "0", "--workers", "1"])
    _wait_until_training(proc)
    line = stop_and_check(proc, sig, "run the same command again to resume from")
    assert str(tmp_path / "g.dagger") in line and not out.exists()


def test_train_help_states_the_defaults_of_the_configs():
    """An option both models take has no default of its own (None: the model's); its help must quote
    both configs' numbers. The others' defaults are the configs' (tests/bench/test_request_options.py)."""
    from typer.main import get_command

    from bench.cli import app
    from explore.gcn import TrainConfig

    helps = {p.opts[0]: p.help or "" for p in get_command(app).commands["train"].params}  # type: ignore[attr-defined]
    g, t = GnnTrainConfig(), TrainConfig()
    assert f"({g.seed:g})" in helps["--seed"] and t.seed == g.seed
    for option, gcn_value, gnn_value in (("--batch-graphs", t.batch_graphs, g.batch_decisions),
                                         ("--epochs", t.epochs_per_round, g.epochs), ("--lr", t.lr, g.lr),
                                         ("--hidden", t.hidden, g.hidden)):
        assert f"gcn {gcn_value:g}" in helps[option] or f"({gcn_value:g})" in helps[option], (option, helps[option])
        assert f"gnn {gnn_value:g}" in helps[option] or f"({gnn_value:g})" in helps[option], (option, helps[option])
