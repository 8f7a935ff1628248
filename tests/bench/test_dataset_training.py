"""Teacher dataset files and training from a folder, on a real tiny dataset."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bench.learn.dataset import DatasetSpec, generate, load_dataset, map_path, read_samples
from bench.learn.requests import TrainRequest
from bench.learn.training import split_maps, train_from_dataset
from bench.requests import ExecutorRequest
from explore.config import make_config
from explore.episode import run_episode, run_trial
from explore.gcn import TeacherPolicy, TrainConfig, load_weights
from explore.seeds import TRAIN, TrialSeeds


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ds")
    summary = generate(folder, 3, DatasetSpec(seed=5))
    assert summary == {"maps": 3, "generated": 3, "decisions_generated": summary["decisions_generated"],
                       "failed": []}
    return folder


def test_a_truncated_map_file_is_one_line_and_exit_2(tiny_dataset, tmp_path):
    import shutil

    from tests.bench.harness_helpers import invoke

    bad = tmp_path / "bad"
    shutil.copytree(tiny_dataset, bad)
    f = map_path(bad, 1)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    run = invoke("train", str(bad), "--weights", str(tmp_path / "w.pt"), "--rounds", "1", "--epochs", "1")
    assert run.exit_code == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert lines[-1].startswith(f"explore-bench: error: {f} cannot be read as a dataset map: ")
    assert "Traceback" not in run.stderr
    assert not (tmp_path / "w.pt").exists()


def test_the_dataset_command_records_its_request(tmp_path):
    from typer.testing import CliRunner

    from bench.cli import app

    out = tmp_path / "d"
    res = CliRunner().invoke(app, ["dataset", str(out), "--maps", "1", "--map-size", "20", "--seed", "4",
                                   "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "request.json").read_text()) == {
        "out": str(out), "maps": 1, "spec": {"profile": "paper", "map_size": 20.0, "seed": 4},
        "executor": {"executor": None, "workers": 1, "address": None}}
    assert [p.name for p in sorted(out.glob("map_*.npz"))] == ["map_00000.npz"]


def test_datasets_run_on_the_shared_executors_with_the_same_maps(tiny_dataset, tmp_path):
    """The local process pool (the executor of `run`) writes the same map files as the serial run."""
    summary = generate(tmp_path, 2, DatasetSpec(seed=5), ExecutorRequest("local", 2))
    assert summary["generated"] == 2 and summary["failed"] == []
    for i in range(2):
        a, b = read_samples(map_path(tiny_dataset, i)), read_samples(map_path(tmp_path, i))
        assert len(a) == len(b) > 0
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x.graph.features, y.graph.features)
            np.testing.assert_array_equal(x.rewards, y.rewards)


def test_files_round_trip_the_teacher_samples(tiny_dataset):
    cfg = make_config("paper", 40)
    seeds = TrialSeeds(5, 40, 1, TRAIN)
    teacher = TeacherPolicy(cfg, seeds.policy_rng("em_teacher"))
    run_episode(cfg, seeds, teacher)
    back = read_samples(map_path(tiny_dataset, 1))
    assert len(back) == len(teacher.samples) > 3
    for a, b in zip(teacher.samples, back):
        np.testing.assert_array_equal(a.graph.features, b.graph.features)
        np.testing.assert_array_equal(a.graph.edges, b.graph.edges)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.labels, b.labels)
        assert a.labels.max() == 1  # the best frontier is always labelled 1
        norm = (a.rewards - a.rewards.min()) / max(np.ptp(a.rewards), 1e-300)
        assert np.array_equal(a.labels.astype(bool), (norm > 0.95) | (np.ptp(a.rewards) == 0))


def test_generation_resumes_and_refuses_another_spec(tiny_dataset):
    before = {p.name: p.stat().st_mtime_ns for p in tiny_dataset.glob("map_*.npz")}
    summary = generate(tiny_dataset, 3, DatasetSpec(seed=5))
    assert summary["generated"] == 0
    assert before == {p.name: p.stat().st_mtime_ns for p in tiny_dataset.glob("map_*.npz")}
    with pytest.raises(ValueError, match="another spec"):
        generate(tiny_dataset, 3, DatasetSpec(seed=6))
    assert json.loads((tiny_dataset / "dataset.json").read_text())["seed"] == 5


def test_training_seeds_never_meet_evaluation_seeds():
    a = TrialSeeds(0, 40, 3, TRAIN).streams(0)[0].random(4)
    b = TrialSeeds(0, 40, 3).streams(0)[0].random(4)
    assert not np.array_equal(a, b)


def test_split_holds_out_the_last_maps():
    assert split_maps(10, 0.1) == (list(range(9)), [9])
    assert split_maps(1, 0.1) == ([0], [])


def test_train_writes_weights_curve_and_card_and_gcn_runs(tiny_dataset, tmp_path):
    out = tmp_path / "w.pt"
    tc = TrainConfig(rounds=2, batch_graphs=8, epochs_per_round=20, hidden=32, seed=1)
    card = train_from_dataset(tiny_dataset, out, tc)
    assert out.is_file() and out.with_suffix(".loss.png").stat().st_size > 1000
    assert card["dataset"]["heldout_maps"] == 1 and card["heldout_top1_label_rate"]["decisions"] > 0
    assert "Held-out decisions" in out.with_suffix(".card.md").read_text()
    model, meta = load_weights(out, make_config("paper", 40))
    assert meta["hidden"] == 32 and meta["profile"] == "paper"

    from explore.records import NullObserver

    class Keep(NullObserver):
        def __init__(self):
            self.d = []

        def on_decision(self, d):
            self.d.append(d)

    keep = Keep()
    summary = run_trial(make_config("paper", 40), 0, 0, "gcn", keep, weights=str(out))
    assert summary.reason == "explored" and keep.d
    for d in keep.d:
        assert d.choice == int(np.argmax(d.extras["probability"]))
        assert set(d.timings) == {"graph_s", "forward_s"}


def test_load_dataset_rejects_a_foreign_folder(tmp_path):
    with pytest.raises(ValueError, match="not a dataset folder"):
        load_dataset(tmp_path)


def test_shipped_weights_load_for_the_paper_profile():
    from explore.gcn import shipped_weights

    model, meta = load_weights(shipped_weights("paper"), make_config("paper", 40))
    assert meta["profile"] == "paper" and meta["hidden"] == 1000
    assert meta["card"]["dataset"]["maps"] >= 500
    assert not model.training


@pytest.mark.parametrize("content,needle", [(None, "not found"), (b"garbage", "corrupt")])
def test_run_with_bad_weights_is_one_line_and_exit_2(tmp_path, content, needle):
    from typer.testing import CliRunner

    from bench.cli import app

    w = tmp_path / "w.pt"
    if content is not None:
        w.write_bytes(content)
    res = CliRunner().invoke(app, ["run", "--trials", "1", "--policies", "gcn", "--weights", str(w),
                                   "--out", str(tmp_path / "out"), "--name", "x", "--executor", "serial"])
    assert res.exit_code == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0]
    assert not (tmp_path / "out" / "x").exists()


def test_train_and_dataset_bad_input(tmp_path):
    from typer.testing import CliRunner

    from bench.cli import app

    r = CliRunner()
    res = r.invoke(app, ["train", str(tmp_path), "--weights", str(tmp_path / "w.pt")])
    assert res.exit_code == 2 and "not a dataset folder" in res.stderr
    res = r.invoke(app, ["dataset", str(tmp_path / "d"), "--maps", "0"])
    assert res.exit_code == 2 and "--maps" in res.stderr
    res = r.invoke(app, ["dataset", str(tmp_path / "d"), "--maps", "1", "--profile", "nope"])
    assert res.exit_code == 2 and "Invalid value for '--profile'" in res.stderr


# --- train's command line: impossible values, defaults from the configs, signals, a full disk (issue 27) ---

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("model", ["gcn", "gnn"])
@pytest.mark.parametrize("option, value", [("--lr", "0"), ("--hidden", "0"), ("--epochs", "0"), ("--batch-graphs", "0"),
                                           ("--lr", "-0.001"), ("--lr", "nan"), ("--heldout", "1"), ("--seed", "-1")])
def test_train_refuses_impossible_values_in_one_line(tiny_dataset, tmp_path, model, option, value):
    """0 no longer silently becomes the default (``x or default``): one line, exit 2, nothing written."""
    from typer.testing import CliRunner

    from bench.cli import app

    out = tmp_path / "w" / "w.pt"
    res = CliRunner().invoke(app, ["train", str(tiny_dataset), "--model", model, "--weights", str(out), option, value])
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and option in lines[0] and "must be" in lines[0], lines
    assert not (tmp_path / "w").exists()


def test_train_takes_its_defaults_from_train_config(tiny_dataset, tmp_path):
    from dataclasses import asdict, replace

    from typer.testing import CliRunner

    from bench.cli import app

    out = tmp_path / "w.pt"
    res = CliRunner().invoke(app, ["train", str(tiny_dataset), "--weights", str(out), "--rounds", "1", "--epochs",
                                   "3", "--hidden", "16"])
    assert res.exit_code == 0, res.output
    card = json.loads(out.with_suffix(".card.json").read_text())
    assert card["schedule"] == asdict(replace(TrainConfig(), rounds=1, epochs_per_round=3, hidden=16))
    assert card["dataset"]["heldout_maps"] == 1  # train_from_dataset's held-out fraction, 0.1 of 3 maps
    assert card["request"]["model"] == "gcn" and card["request"]["gcn"] == card["schedule"]
    assert card["request"]["heldout_fraction"] == TrainRequest.heldout_fraction
    # the card names no path of this machine: both were absolute, outside the current folder
    assert (card["request"]["data"], card["request"]["weights"]) == (tiny_dataset.name, "w.pt")
    assert str(tmp_path) not in out.with_suffix(".card.json").read_text()


def test_a_card_records_paths_that_mean_something_on_another_machine(tmp_path, monkeypatch):
    from bench.learn.train import portable_path

    monkeypatch.chdir(tmp_path)
    assert portable_path("recordings/datasets/paper40") == "recordings/datasets/paper40"  # as given
    assert portable_path(tmp_path / "recordings" / "gnn" / "gnn.pt") == "recordings/gnn/gnn.pt"  # under cwd
    assert portable_path(tmp_path.parent / "elsewhere" / "paper40") == "paper40"  # the name alone


def _start_train(args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "bench.cli", "train", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_until_training(proc: subprocess.Popen) -> None:
    """Until the process catches SIGTERM and SIGHUP (Python leaves both at their default action, so
    this is train's stop handler in place), read off /proc/<pid>/status."""
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            status = Path(f"/proc/{proc.pid}/status").read_text()
        except OSError:
            status = ""
        caught = int(next((ln.split()[1] for ln in status.splitlines() if ln.startswith("SigCgt:")), "0"), 16)
        if all(caught >> (s - 1) & 1 for s in (signal.SIGTERM, signal.SIGHUP)):
            time.sleep(0.5)
            return
        time.sleep(0.1)
    proc.kill()
    raise AssertionError(f"train never installed its stop handler: {proc.communicate()}")


def stop_and_check(proc: subprocess.Popen, sig: int, needle: str) -> str:
    os.kill(proc.pid, sig)
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    assert proc.returncode == 128 + sig, err
    ours = [line for line in err.splitlines() if line.startswith("explore-bench")]
    assert len(ours) == 1 and needle in ours[0] and signal.Signals(sig).name in ours[0], err
    assert "Traceback" not in err
    return ours[0]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_gcn_train_exits_with_its_signal_and_one_line(tiny_dataset, tmp_path, sig):
    out = tmp_path / "w.pt"
    proc = _start_train([str(tiny_dataset), "--weights", str(out), "--rounds", "100000", "--hidden", "16"])
    _wait_until_training(proc)
    stop_and_check(proc, sig, "interrupted; nothing written")
    assert list(tmp_path.iterdir()) == []


@pytest.fixture
def small_disk(tmp_path):
    """A real 1 MB tmpfs (mounting needs root and a kernel that allows it; skipped elsewhere)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command here")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_train_onto_a_full_disk_is_one_line_and_leaves_no_weights_without_their_card(tiny_dataset, small_disk):
    from typer.testing import CliRunner

    from bench.cli import app

    out = small_disk / "w.pt"
    args = ["train", str(tiny_dataset), "--weights", str(out), "--rounds", "1", "--epochs", "3", "--hidden", "64"]
    # the weight file (~3 KB) would fit, its loss curve and cards not
    filler = small_disk / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError:
            pass
    os.truncate(filler, filler.stat().st_size - 3 * 4096)
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("explore-bench")]  # the rest: the progress bar
    assert len(lines) == 1 and lines[0].startswith("explore-bench: error: no space left on the device of"), lines
    assert "Traceback" not in res.stderr
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]  # no weights, no card, no temporaries
    filler.unlink()
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert {p.name for p in small_disk.iterdir()} == {"w.pt", "w.card.json", "w.card.md", "w.loss.png"}
    load_weights(out, make_config("paper", 40))


@pytest.mark.parametrize("stem", ["gcn_paper", "gcn_lab", "gnn_paper", "gnn_lab"])
def test_a_shipped_card_names_no_path_of_the_machine_it_was_trained_on(stem):
    """The rule of ``bench.learn.train.portable_path`` holds for the shipped files: the card beside the
    weights and the card inside them are the same, and the request they record has no absolute path."""
    import torch

    from explore.weights import unpack

    models = REPO / "explore" / "models"
    card = json.loads((models / f"{stem}.card.json").read_text())
    fmt = torch.load(models / f"{stem}.pt", map_location="cpu", weights_only=True)["format"]
    meta, _, _ = unpack(models / f"{stem}.pt", fmt, stem.split("_")[0].upper())
    assert meta["card"] == card
    for key in ("data", "weights"):
        assert not Path(card["request"][key]).is_absolute(), (key, card["request"][key])
