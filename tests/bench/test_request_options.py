"""One home per option (issue 23): every option of ``run``, ``dataset``, ``train``, ``timing``,
``reproduce`` and ``reference build`` is listed from
the command itself (typer's click command) and its default compared with the field of the request
that owns it; an option with no default of its own (None) must be one that the request fills in."""

from __future__ import annotations

from dataclasses import fields
from enum import Enum
from pathlib import Path

import pytest
from typer.main import get_command

from bench.cli import app
from bench.errors import UsageError
from bench.executors import ray_available
from bench.learn.requests import SHARED_TRAIN_OPTIONS, DaggerConfig, DatasetRequest, DatasetSpec, TrainRequest
from bench.parse import parse_pairs
from bench.progress import PROGRESS_INTERVAL_S
from bench.reference import ReferenceRequest
from bench.reproduce import ReproduceRequest
from bench.requests import ExecutorRequest, field_default
from bench.run_request import RunOptions, parse_map_sizes
from bench.tools.requests import TimingRequest
from explore.training_config import GnnTrainConfig, TrainConfig

EXECUTOR = {"workers": (ExecutorRequest, "workers"), "executor": (ExecutorRequest, "executor"),
            "address": (ExecutorRequest, "address")}
#: How a command shows its work (not part of what it computes): no request field.
PRESENTATION = (None, None)
#: ``--progress-interval`` of run and reproduce: how often a line is printed, one home.
PROGRESS = (lambda: PROGRESS_INTERVAL_S, None)
#: command -> {parameter name: (request class, field), or (a function giving the default, None)};
#: every parameter of the command is listed.
HOMES = {
    "run": {"trials": (RunOptions, "trials"), "policies": (RunOptions, "policies"),
            "map_sizes": (RunOptions, "map_sizes"), "profile": (RunOptions, "profile"), "seed": (RunOptions, "seed"),
            "out": (RunOptions, "out"), "name": (RunOptions, "name"), "workers": (ExecutorRequest, "workers"),
            "address": (ExecutorRequest, "address"),
            "executor": (lambda: field_default(RunOptions, "executor").executor, None),
            "record": (RunOptions, "record"), "em_mode": (RunOptions, "em_mode"), "weights": (RunOptions, "weights"),
            "policy_arg": (RunOptions, "policy_args"), "policy_alias": (RunOptions, "policy_aliases"),
            "set_": (RunOptions, "sets"), "config_file": (RunOptions, "config_file"),
            "trial_timeout": (RunOptions, "trial_timeout"), "allow_code_change": (RunOptions, "allow_code_change"),
            "live": (RunOptions, "live"), "progress_interval": PROGRESS, "json_out": PRESENTATION,
            # the reference results fix trials, map sizes, profile and seed (bench.reference.pair_with)
            "reference_results": PRESENTATION},
    "dataset": {"out": (DatasetRequest, "out"), "maps": (DatasetRequest, "maps"),
                "map_size": (DatasetSpec, "map_size"), "profile": (DatasetSpec, "profile"),
                "seed": (DatasetSpec, "seed"), **EXECUTOR},
    "train": {"data": (TrainRequest, "data"), "model": (TrainRequest, "model"), "weights": (TrainRequest, "weights"),
              "old_out": (TrainRequest, "weights"), "rounds": (TrainConfig, "rounds"),
              "loss_nodes": (TrainConfig, "loss_nodes"), "dagger_rounds": (DaggerConfig, "rounds"),
              "dagger_maps": (DaggerConfig, "maps_per_round"), "dagger_sizes": (DaggerConfig, "sizes"),
              "beta": (DaggerConfig, "beta"), "epochs_warm": (GnnTrainConfig, "epochs_warm"),
              "critical_weight": (GnnTrainConfig, "critical_weight"), "stake_weight": (GnnTrainConfig, "stake_weight"),
              "tau": (GnnTrainConfig, "tau"), "target_scale": (GnnTrainConfig, "target_scale"),
              "distance_term": (GnnTrainConfig, "distance_term"),
              "distance_floor": (GnnTrainConfig, "distance_floor"),
              "regret_weight": (GnnTrainConfig, "regret_weight"),
              "compare_readout": (GnnTrainConfig, "compare_readout"),
              "size_balance": (GnnTrainConfig, "size_balance"),
              "heldout": (TrainRequest, "heldout_fraction"),
              "chosen_on": (TrainRequest, "chosen_on"), **EXECUTOR,
              **{name: (None, name) for name in SHARED_TRAIN_OPTIONS}},
    "timing": {"profile": (TimingRequest, "profile"), "trials": (TimingRequest, "trials"),
               "seed": (TimingRequest, "seed"), "split": (TimingRequest, "split"), "bucket": (TimingRequest, "bucket"),
               "json_out": (TimingRequest, "json"), "decisions": (TimingRequest, "decisions"),
               "gcn": (TimingRequest, "decisions"), "gnn": (TimingRequest, "decisions"),
               "gcn_trials": (TimingRequest, "gcn_trials"), "weights": (TimingRequest, "weights"),
               "against": (TimingRequest, "against"), "pairs": (TimingRequest, "pairs")},
    "reproduce": {"which": (ReproduceRequest, "which"), "trials": (ReproduceRequest, "trials"),
                  "out": (ReproduceRequest, "out"), "committed": (ReproduceRequest, "committed"),
                  "workers": (ExecutorRequest, "workers"), "address": (ExecutorRequest, "address"),
                  "executor": (lambda: field_default(ReproduceRequest, "executor").executor, None),
                  "progress_interval": PROGRESS, "json_out": PRESENTATION},
    "reference build": {"run_dirs": (ReferenceRequest, "run_dirs"), "name": (ReferenceRequest, "name"),
                        "out": (ReferenceRequest, "out")},
}
#: Parameters whose default None stands for the request's default, not for a value of None.
NONE_MEANS_DEFAULT = {("run", "policy_arg"), ("run", "policy_alias"), ("run", "set_"), ("run", "trial_timeout"),
                      ("train", "dagger_sizes"), ("timing", "decisions"), ("timing", "gcn"),
                      ("timing", "gnn"), ("train", "old_out"),
                      ("train", "weights")}


def _params(command: str) -> dict:
    cmd = get_command(app)
    for word in command.split():
        cmd = cmd.commands[word]  # type: ignore[attr-defined]
    return {p.name: p for p in cmd.params}


@pytest.mark.parametrize("command", sorted(HOMES))
def test_every_option_default_is_its_requests(command):
    params = _params(command)
    assert set(params) == set(HOMES[command]), "list every option of the command with its home"
    for name, p in params.items():
        cls, field = HOMES[command][name]
        if (cls, field) == PRESENTATION:
            continue
        if field is None:  # the default of a nested request
            assert (p.default.value if isinstance(p.default, Enum) else p.default) == cls(), (command, name)
            continue
        if cls is None:  # both models take it: None, each model's config fills in its own
            assert p.default is None, (command, name)
            gcn_field, gnn_field = SHARED_TRAIN_OPTIONS[name]
            assert field_default(TrainConfig, gcn_field) is not None
            assert field_default(GnnTrainConfig, gnn_field) is not None
            continue
        if p.required:  # the request has no default either
            with pytest.raises(KeyError):
                field_default(cls, field)
            continue
        default = p.default.value if isinstance(p.default, Enum) else p.default
        want = field_default(cls, field)
        if (command, name) in NONE_MEANS_DEFAULT:
            assert default is None, (command, name)
        elif command == "timing" and name == "split":
            assert tuple(parse_pairs(default, "--split")) == want
        elif command == "run" and name == "map_sizes":
            assert parse_map_sizes(default) == want
        else:
            assert default == want and type(default) is type(want), (command, name, default, want)


def test_the_shared_options_set_the_fields_both_configs_have():
    for gcn_field, gnn_field in SHARED_TRAIN_OPTIONS.values():
        assert gcn_field in {f.name for f in fields(TrainConfig)}
        assert gnn_field in {f.name for f in fields(GnnTrainConfig)}


@pytest.mark.parametrize("make, needle", [
    (lambda: TrainConfig(lr=0.0), "--lr must be > 0, got 0"),
    (lambda: GnnTrainConfig(stake_weight=-1.0), "--stake-weight must be >= 0, got -1"),
    (lambda: DaggerConfig(beta=1.5), "--beta must be in [0, 1], got 1.5"),
    (lambda: DatasetRequest(maps=0), "--maps must be in [1, 1000000], got 0"),
    (lambda: DatasetSpec(profile="nope"), "--profile must be one of paper, lab, got 'nope'"),
    (lambda: ExecutorRequest("local", 0), "--workers must be at least 1, got 0"),
    (lambda: ExecutorRequest("local", address="auto"), "--address is for --executor ray, not local"),
    (lambda: ExecutorRequest(workers=10_000), "is more than 4 per core"),
    (lambda: TimingRequest(split=((40.0, "nope"),)), "--split: unknown policy 'nope'"),
    (lambda: ReproduceRequest("paper", trials=0), "--trials must be in [1, 100000], got 0"),
    (lambda: ReferenceRequest((Path("r"),), "Paper"), "--name 'Paper': 1-64 lowercase letters"),
    (lambda: RunOptions(trials=0), "--trials must be in [1, 100000], got 0"),
    (lambda: RunOptions(map_sizes=(40.0, 0.0)), "--map-sizes must be positive, got 0"),
    (lambda: RunOptions(map_sizes=(5000.0,)), "--map-sizes must be at most 1000 m, got 5000"),
    (lambda: RunOptions(profile="nope"), "unknown profile 'nope'; known: paper, lab"),
    (lambda: RunOptions(seed=-1), "--seed must be in [0, 9223372036854775807], got -1"),
    (lambda: RunOptions(trial_timeout=-1.0), "--trial-timeout must be 0 (no limit) or a positive number"),
    (lambda: RunOptions(em_mode="both"), "--em-mode must be belief or oracle, got 'both'"),
    (lambda: RunOptions(name=".hidden"), "--name must be 1-100 letters"),
    (lambda: RunOptions(executor=ExecutorRequest("local", 0)), "--workers must be at least 1, got 0"),
    # without Ray installed (the README's set-up) the Ray request is refused first, in one line too
    (lambda: RunOptions(live=True, executor=ExecutorRequest("ray")),
     "--live streams to a viewer on this machine's" if ray_available() else "--executor ray needs Ray"),
])
def test_requests_refuse_impossible_values_in_one_line(make, needle):
    """The bounds live in the requests: a library caller meets the same refusal as the command line
    (the science core's configs raise ValueError, which the harness shows as a usage error)."""
    with pytest.raises((UsageError, ValueError)) as info:
        make()
    assert needle in str(info.value) and "\n" not in str(info.value)



def test_the_cli_imports_no_numpy_so_timing_pins_its_threads_first():
    """The requests are light: importing the CLI (which declares every option with its request's
    default) loads no numpy, so ``timing`` pins the threads before numpy reads them."""
    import subprocess
    import sys
    from pathlib import Path

    code = "import sys\nimport bench.cli\nprint('numpy' in sys.modules)\n"
    done = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "False", done.stderr


def test_python_m_timing_builds_the_same_request():
    from bench.tools.timing import request_from_argv

    assert request_from_argv([]) == TimingRequest()
    assert request_from_argv(["--split", "20:random", "--gnn", "40,100", "--trials", "3"]) == TimingRequest(
        trials=3, split=((20.0, "random"),), decisions=(("gnn", (40.0, 100.0)),))
    assert request_from_argv(["--decisions", "gnn=40", "--gcn", "60", "--decisions", "gcn=20"]) == TimingRequest(
        decisions=(("gcn", (60.0,)), ("gnn", (40.0,)), ("gcn", (20.0,))))
    with pytest.raises(UsageError, match="'nearest' is not a learned policy; learned: gcn, gnn"):
        request_from_argv(["--decisions", "nearest=40"])
    with pytest.raises(UsageError, match="--bucket must be at least 1, got 0"):
        request_from_argv(["--bucket", "0"])
