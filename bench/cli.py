"""The ``explore-bench`` command line: a thin shell over the library functions of bench.

Errors: every ``bench.errors.BenchError`` raised by a command is caught once (``bench.shell``'s
``BenchGroup.main``) and printed as one line ``explore-bench: error: ...`` with its exit code;
so are the command line's own usage errors (an unknown option, a missing argument). Exit codes:
0 everything done; 1 some trial failed (the others ran; see the manifest) or the disk filled up;
2 bad input (one line on stderr, nothing written or overwritten); 130, 143, 129 interrupted by
SIGINT, SIGTERM, SIGHUP (resume with the same command and ``--name``).

Heavy modules (gtsam, numba, torch, pyarrow, matplotlib) are imported only inside the commands that
need them, so ``--help``, ``policies`` and ``view`` start fast. Every option's default is read from
the request that owns it (a test checks each); options several commands take are in ``bench.shell``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Optional

import typer
from rich.console import Console
from typer import Argument, Option, echo

from bench import shell
from bench.learn.requests import DaggerConfig, DatasetRequest, DatasetSpec, TrainRequest, train_request
from bench.parse import MAX_SEED
from bench.progress import PROGRESS_INTERVAL_S, bar
from bench.reference import ReferenceRequest
from bench.report.spec import MARGIN as REPORT_MARGIN
from bench.report.spec import Style as ReportStyle
from bench.reproduce import ReproduceRequest
from bench.requests import build, field_default
from bench.run_request import MAX_TRIALS, RunOptions, parse_map_sizes, parse_policies
from bench.shell import PROG, EMMode, ExecutorName, Profile
from bench.tools.requests import TimingRequest, split_text
from explore.training_config import GnnTrainConfig, TrainConfig

app = shell.make_app()


@app.command()
def run(
    ctx: typer.Context,
    trials: int = Option(RunOptions.trials, "--trials", min=1, max=MAX_TRIALS, help="Seeded worlds per map size."),
    policies: Optional[str] = Option(None, "--policies", metavar="P1,P2", help="Comma-separated policies (default: "
                                     "the paper's: nearest, random, em, gcn, gnn; all: every registered one, plugins "
                                     "too)."),
    map_sizes: str = Option(",".join(f"{s:g}" for s in RunOptions.map_sizes), "--map-sizes", metavar="L1,L2",
                            help="Comma-separated map sides, metres."),
    profile: shell.ProfileOpt = Profile(RunOptions.profile),
    seed: int = Option(RunOptions.seed, "--seed", min=0, max=MAX_SEED - 1, help="Root seed of the whole run."),
    out: Path = Option(RunOptions.out, "--out", help="Folder that holds run folders."),
    name: Optional[str] = Option(RunOptions.name, "--name", help="Run folder name (default: run-<timestamp>). An "
                                 "existing folder of the same request is resumed (or grown)."),
    workers: shell.WorkersOpt = None,
    executor: shell.ExecutorOpt = ExecutorName(field_default(RunOptions, "executor").executor),
    address: shell.AddressOpt = None,
    record: bool = Option(RunOptions.record, "--record/--no-record", help="Write a Rerun .rrd per trial and policy."),
    em_mode: Optional[EMMode] = Option(RunOptions.em_mode, "--em-mode", help="EM forward simulation (default: the "
                                       "profile's)."),
    weights: Optional[Path] = Option(RunOptions.weights, "--weights", metavar="PATH", help="Weights of the learned "
                                     "policy (default: the ones shipped for the profile)."),
    policy_arg: Optional[list[str]] = Option(None, "--policy-arg", metavar="NAME.KEY=VALUE", help="An argument of "
                                             "policy NAME's factory (repeatable), e.g. em.alpha_start=3."),
    policy_alias: Optional[list[str]] = Option(None, "--policy-alias", metavar="ALIAS=POLICY", help="Run POLICY "
                                               "under the name ALIAS too (repeatable), e.g. em-a3=em with "
                                               "--policy-arg em-a3.alpha_start=3."),
    set_: Optional[list[str]] = Option(None, "--set", metavar="SECTION.FIELD=VALUE", help="Change one config field "
                                       "over the profile (repeatable), e.g. sensor.max_range=8 (explore/config.py; "
                                       "angles in radians)."),
    config_file: Optional[Path] = Option(RunOptions.config_file, "--config", metavar="FILE.toml", help="Config "
                                         "sections over the profile (\\[sensor] max_range = 8); --set wins."),
    progress_interval: shell.IntervalOpt = PROGRESS_INTERVAL_S,
    json_out: shell.JsonOpt = False,
    reference_results: Optional[str] = Option(None, "--reference-results", metavar="NAME|DIR", help="Run on the "
                                              "worlds and conditions of these reference results (shipped name or "
                                              "folder), after a spot-check, and report paired against them."),
    trial_timeout: Optional[float] = Option(None, "--trial-timeout", metavar="SECONDS", help="Stop a trial after "
                                            "this long, record it failed and go on (0: no limit; default: 30 min)."),
    allow_code_change: bool = Option(RunOptions.allow_code_change, "--allow-code-change", help="Resume or grow a run "
                                     "although a policy's code changed (recorded in the manifest)."),
    live: bool = Option(RunOptions.live, "--live", help="Stream running trials to a Rerun viewer (native, else web)."),
) -> None:
    """Run every policy on the same seeded trials; write recordings, tables and a manifest."""
    from bench.parse import parse_aliases, parse_assignments
    from bench.runner import run_and_print

    pairing = None
    if reference_results is not None:  # the reference fixes what the command line leaves out
        from bench.reference import pair_with

        given: dict[str, Any] = {k: v for k, v in (("profile", profile.value), ("trials", trials), ("seed", seed),
                                                   ("map_sizes", map_sizes)) if shell.given(ctx, k)}
        pairing = pair_with(reference_results, **given)
        trials, map_sizes, seed = pairing.part.trials, pairing.map_sizes, pairing.part.seed
        profile = Profile(pairing.part.profile)
    options = build(
        RunOptions, trials=trials, policies=parse_policies(policies), map_sizes=parse_map_sizes(map_sizes),
        profile=profile.value, seed=seed, out=out, name=name, executor=shell.executor(executor, workers, address),
        record=record, em_mode=em_mode.value if em_mode is not None else None, weights=weights,
        policy_args=parse_assignments(policy_arg, "--policy-arg", "NAME"), policy_aliases=parse_aliases(policy_alias),
        sets=parse_assignments(set_, "--set", "SECTION"), config_file=config_file, trial_timeout=trial_timeout,
        allow_code_change=allow_code_change, live=live)
    outcome = run_and_print(options, pairing=pairing, progress_interval=progress_interval, json_out=json_out,
                            echo=lambda line, err=False: echo(line, err=err))
    if outcome.failed:
        raise typer.Exit(1)


@app.command()
def compare(run_a: Path = Argument(..., help="A run folder."), run_b: Path = Argument(..., help="Another run folder."),
            rtol: float = Option(0.0, "--rtol", min=0.0, help="Relative tolerance for floating-point values."),
            atol: float = Option(0.0, "--atol", min=0.0, help="Absolute tolerance for floating-point values.")) -> None:
    """Check that two runs have identical tables (every column except wall-clock times). Exit 0
    identical, 1 they differ, 2 a run cannot be read."""
    from bench.tools.determinism import compare_lines

    notes, diffs, same = compare_lines(run_a, run_b, rtol=rtol, atol=atol)
    for line in notes:
        echo(line, err=True)
    for line in diffs:
        echo(line)
    if diffs:
        raise typer.Exit(1)
    echo(same)


@app.command()
def dataset(
    out: Path = Argument(DatasetRequest.out, help="Dataset folder (created; resumed)."),
    maps: int = Option(DatasetRequest.maps, "--maps", metavar="N", help="Training maps (EM-teacher trials)."),
    map_size: float = Option(DatasetSpec.map_size, "--map-size", help="Map side, metres."),
    profile: shell.ProfileOpt = Profile(DatasetSpec.profile),
    seed: int = Option(DatasetSpec.seed, "--seed", help="Root seed of the training domain (never an evaluation seed)."),
    workers: shell.WorkersOpt = None,
    executor: shell.ExecutorOpt = None,
    address: shell.AddressOpt = None,
) -> None:
    """Run the EM teacher on training maps and store graphs, rewards and labels for the learned policies."""
    from bench.learn.dataset import make_dataset

    request = DatasetRequest(out, maps, DatasetSpec(profile.value, map_size, seed),
                             shell.executor(executor, workers, address))
    with bar("maps", "decisions {task.fields[decisions]}", maps, decisions=0) as update:
        result = make_dataset(request, lambda done, total, decisions: update(completed=done, decisions=decisions))
    echo(f"dataset folder: {out} ({result.generated} maps generated now, {result.decisions} decisions)")
    for index, error in result.failed:
        echo(f"failed: map {index}: {error}", err=True)
    if result.failed:
        raise typer.Exit(1)


@app.command()
def train(
    data: Path = Argument(..., help="A dataset folder made by `explore-bench dataset`."),
    model: str = Option(TrainRequest.model, "--model", help="A learned policy with a trainer (explore.registry): gcn "
                        "(the paper's GCN), gnn (message passing + DAgger), or a plugin's."),
    weights: Optional[Path] = Option(None, "--weights", metavar="FILE.pt", help="Weight file to write (default "
                                     "recordings/<model>/<model>.pt); `run --weights` reads it."),
    old_out: Optional[Path] = Option(None, "--out", hidden=True, help="The former name of --weights."),
    rounds: int = Option(TrainConfig.rounds, "--rounds", help="gcn: rounds, a new random batch of graphs each."),
    batch_graphs: Optional[int] = Option(None, "--batch-graphs", help=f"Graphs (decisions) per batch (gcn "
                                         f"{TrainConfig.batch_graphs}, gnn {GnnTrainConfig.batch_decisions})."),
    epochs: Optional[int] = Option(None, "--epochs", help=f"gcn: steps per batch ({TrainConfig.epochs_per_round}); "
                                   f"gnn: epochs of the first fit ({GnnTrainConfig.epochs})."),
    lr: Optional[float] = Option(None, "--lr", help=f"Adam learning rate (gcn {TrainConfig.lr:g}, gnn "
                                 f"{GnnTrainConfig.lr:g})."),
    hidden: Optional[int] = Option(None, "--hidden", help=f"Hidden units (gcn {TrainConfig.hidden}, gnn "
                                   f"{GnnTrainConfig.hidden})."),
    loss_nodes: str = Option(TrainConfig.loss_nodes, "--loss-nodes", help="gcn: all (pose/landmark labels 0) or "
                             "frontiers."),
    dagger_rounds: int = Option(DaggerConfig.rounds, "--dagger-rounds", help="gnn: rounds after the teacher fit."),
    dagger_maps: int = Option(DaggerConfig.maps_per_round, "--dagger-maps", help="gnn: fresh training maps rolled "
                              "out per round."),
    dagger_sizes: Optional[str] = Option(None, "--dagger-sizes", metavar="L[:MAPS],...", help="gnn: mixed-size "
                                         "DAgger, the map sides of every round and their maps (default --dagger-maps), "
                                         "e.g. 40,60:30,100:15 (default: the dataset's size only)."),
    beta: float = Option(DaggerConfig.beta, "--beta", help="gnn: teacher-control probability of round 1 (falls to 0)."),
    epochs_warm: int = Option(GnnTrainConfig.epochs_warm, "--epochs-warm", help="gnn: epochs on all data per round."),
    critical_weight: float = Option(GnnTrainConfig.critical_weight, "--critical-weight", help="gnn: loss weight of a "
                                    "decision in which EM rejects the nearest frontier."),
    stake_weight: float = Option(GnnTrainConfig.stake_weight, "--stake-weight", help="gnn: weigh a decision by 1 + "
                                 "this x (what the nearest frontier loses there) / (median reward span); 0: all "
                                 "alike."),
    tau: float = Option(GnnTrainConfig.tau, "--tau", help="gnn: target temperature, q ∝ exp(normalised EM reward / "
                        "tau)."),
    target_scale: str = Option(GnnTrainConfig.target_scale, "--target-scale", help="gnn: decision (each decision's "
                               "rewards min-max normalised), fixed (raw rewards over the median reward span) or "
                               "capped (over the decision's span, at most the median span)."),
    distance_term: bool = Option(GnnTrainConfig.distance_term, "--distance-term", help="gnn: the readout less a "
                                 "learned weight per 10 m of the frontier's distance."),
    distance_floor: float = Option(GnnTrainConfig.distance_floor, "--distance-floor", help="gnn: with "
                                   "--distance-term, the least weight per 10 m it may learn."),
    regret_weight: float = Option(GnnTrainConfig.regret_weight, "--regret-weight", help="gnn: add this times "
                                  "the expected regret of the softmax (in median reward spans) to the loss."),
    compare_readout: bool = Option(GnnTrainConfig.compare_readout, "--compare-readout", help="gnn: the readout "
                                   "also reads each frontier's state against the nearest frontier's."),
    size_balance: bool = Option(GnnTrainConfig.size_balance, "--size-balance", help="gnn: with --dagger-sizes, "
                                "every map size's decisions weigh the same in all in each fit."),
    workers: shell.RolloutWorkersOpt = None,
    executor: shell.ExecutorOpt = None,
    address: shell.AddressOpt = None,
    heldout: float = Option(TrainRequest.heldout_fraction, "--heldout", help="Fraction of maps held out for "
                            "evaluation."),
    seed: Optional[int] = Option(None, "--seed", help=f"Training seed ({TrainConfig.seed})."),
    chosen_on: str = Option(TrainRequest.chosen_on, "--chosen-on", metavar="TEXT", help="gnn: what these settings "
                            "were chosen on, for the model card (validation trials: root seed 1000, never a reported "
                            "seed)."),
) -> None:
    """Train a learned policy on a dataset; write weights and a model card (gcn: the paper's schedule
    by default; gnn: a teacher fit and DAgger rounds, resumed from <out stem>.dagger/ when run again).
    Defaults: bench.learn.requests and explore.training_config; an impossible value is refused (exit 2)."""
    from bench.learn.train import train as run_training
    from bench.parse import parse_sizes

    if old_out is not None:
        if weights is not None:
            shell.fail("--out is the former name of --weights; give only --weights")
        echo("note: train --out is now --weights (--out names a folder in every other command)", err=True)
        weights = old_out
    shell.load_plugins()  # a plugin's learned model is a --model too
    sizes = parse_sizes(dagger_sizes, dagger_maps) if dagger_sizes is not None else None
    request = train_request(
        data, model, weights, dict(batch_graphs=batch_graphs, epochs=epochs, lr=lr, hidden=hidden, seed=seed),
        gcn=dict(rounds=rounds, loss_nodes=loss_nodes),
        gnn=dict(epochs_warm=epochs_warm, tau=tau, critical_weight=critical_weight, stake_weight=stake_weight,
                 target_scale=target_scale, distance_term=distance_term, distance_floor=distance_floor,
                 regret_weight=regret_weight,
                 compare_readout=compare_readout, size_balance=size_balance),
        dagger=dict(rounds=dagger_rounds, maps_per_round=dagger_maps, beta=beta, sizes=sizes,
                    executor=shell.executor(executor, workers, address)), heldout=heldout, chosen_on=chosen_on)
    with bar("{task.fields[stage]}", "{task.fields[info]}", None, stage=model, info="") as update:
        result = run_training(request, lambda stage, done, total, info: update(completed=done, total=total,
                                                                               stage=stage, info=info))
    for line in result.lines():
        echo(line)


@app.command()
def report(
    run_dirs: list[Path] = Argument(..., metavar="RUN_DIR...", help="Run folders (same seed and profile)."),
    out: Optional[Path] = Option(None, "--out", help="Report folder (default: <first RUN_DIR>/report)."),
    rrd: bool = Option(True, "--rrd/--no-rrd", help="Also write the aggregated curves to report.rrd."),
    figure_width: float = Option(ReportStyle.width_in, "--figure-width", metavar="INCHES", help="Figure width (7.16: "
                                 "an IEEE two-column text width; 3.5: one column)."),
    font_size: float = Option(ReportStyle.font_size, "--font-size", metavar="PT", help="Base font size of the "
                              "figures."),
    reference: Optional[str] = Option(None, "--reference", metavar="POLICY", help="Policy of the paired comparisons "
                                      "(default: em if present, else the first policy)."),
    margin: float = Option(REPORT_MARGIN, "--margin", metavar="FRACTION", help="Equivalence margin of the paired "
                           "TOST, a fraction of the reference's mean."),
    log_y: bool = Option(ReportStyle.log_y, "--log-y/--linear-y", help="Fig. 6 (final uncertainty by map size) on a "
                         "log y axis."),
) -> None:
    """Figures (paper Figs. 4-6), a summary with confidence intervals and paired tests against a reference."""
    from bench.progress import stage_bar
    from bench.report import build_report

    err = Console(stderr=True)
    with stage_bar("report", "reading tables", err) as stage:
        result = build_report(run_dirs, out, rrd=rrd, progress=stage, figure_width=figure_width,
                              font_size=font_size, reference=reference, margin=margin, log_y=log_y)
    for note in result.notes:
        err.print(f"note: {note}", soft_wrap=True, markup=False, highlight=False)
    echo(f"report folder: {result.out} ({len(result.files)} files; summary {result.out / 'summary.md'})")


reference_app = typer.Typer(no_args_is_help=True, help="Reference results: build them from run folders, show them.")
app.add_typer(reference_app, name="reference")


@reference_app.command("build")
def reference_build(
    run_dirs: list[Path] = Argument(..., metavar="RUN_DIR...", help="Finished run folders (any profiles; those of "
                                    "one profile must describe the same worlds)."),
    name: str = Option(..., "--name", help="The reference's name, e.g. paper-v1."),
    out: Optional[Path] = Option(ReferenceRequest.out, "--out", help="Folder to write <name>/ into (default: "
                                 "bench/references, shipped with the package)."),
) -> None:
    """Build a reference (compact per-trial results with checksums) that `run --reference-results`
    pairs new policies against."""
    from bench.reference import build_reference

    for line in build_reference(ReferenceRequest(tuple(run_dirs), name, out), argv=[PROG, *sys.argv[1:]]).lines():
        echo(line)


@reference_app.command("show")
def reference_show(spec: str = Argument(..., metavar="NAME|DIR", help="A shipped reference or its folder.")) -> None:
    """What a reference holds; its checksums are checked."""
    from bench.reference import load_reference

    for line in load_reference(spec).lines():
        echo(line)


@app.command()
def reproduce(
    which: str = Argument(..., metavar="paper|lab|PLAN.toml", help="The plan: paper, lab, or a plan file."),
    trials: Optional[int] = Option(ReproduceRequest.trials, "--trials", help="At most N trials per run: a quick "
                                   "partial check (default: the plan's)."),
    out: Path = Option(ReproduceRequest.out, "--out", help="Folder of the run folders and <plan>-report/."),
    workers: shell.WorkersOpt = None,
    executor: shell.ExecutorOpt = ExecutorName(field_default(ReproduceRequest, "executor").executor),
    address: shell.AddressOpt = None,
    committed: Optional[Path] = Option(ReproduceRequest.committed, "--committed", metavar="DIR", help="Committed "
                                       "report to compare with (default: the plan's)."),
    progress_interval: shell.IntervalOpt = PROGRESS_INTERVAL_S,
    json_out: shell.JsonOpt = False,
) -> None:
    """Every run of a published experiment (docs/reproducing.md), its report, and a comparison with
    the committed numbers: exit 0 when everything agrees, 1 with the differences listed."""
    from bench.progress import RunProgress
    from bench.reproduce import reproduce

    request = ReproduceRequest(which, trials, out, shell.executor(executor, workers, address), committed)
    err = Console(stderr=True)
    with RunProgress(err, interval_s=progress_interval) as progress:
        result = reproduce(request, progress=progress,
                           note=lambda line: err.print(line, soft_wrap=True, markup=False, highlight=False))
    for line in [result.to_json()] if json_out else result.lines():
        echo(line)
    if not result.ok:
        raise typer.Exit(1)


@app.command()
def view(
    run_dir: Path = Argument(..., metavar="RUN_DIR", help="A run folder (made by `explore-bench run`)."),
    map_size: Optional[float] = Option(None, "--map-size", metavar="M", help="Map side, metres (default: the run's "
                                       "smallest)."),
    trial: Optional[int] = Option(None, "--trial", metavar="K", min=0, help="Trial index (default: the lowest)."),
    policy: Optional[list[str]] = Option(None, "--policy", metavar="P", help="A policy to open (repeat, or "
                                         "comma-separate) (default: every policy of the trial)."),
    web: bool = Option(False, "--web", help="Serve the web viewer even where a native one could start."),
    web_port: Optional[int] = Option(None, "--web-port", metavar="P", min=1, max=65535, help="Web viewer page port "
                                     "(default: 9090 if free, else any)."),
    grpc_port: Optional[int] = Option(None, "--grpc-port", metavar="Q", min=1, max=65535, help="Port the recordings "
                                      "are served on (default: 9876 if free, else any)."),
    screenshot: Optional[Path] = Option(None, "--screenshot", metavar="PNG", help="Instead: serve, screenshot the "
                                        "viewer in headless Chromium (see .ci/install-viewer), write PNG, stop."),
) -> None:
    """Open one trial's recordings in the Rerun viewer (native, or the web viewer on 127.0.0.1)."""
    from bench import viewer

    code = viewer.view(run_dir, map_size, trial, policy, web=web, web_port=web_port, grpc_port=grpc_port,
                       screenshot_to=screenshot, echo=echo, note=lambda line: echo(line, err=True))
    if code:
        raise typer.Exit(code)


@app.command()
def timing(
    profile: str = Option(TimingRequest.profile, "--profile", help="Constants profile (explore/config.py)."),
    trials: int = Option(TimingRequest.trials, "--trials", help="Whole 40 m nearest trials for the median."),
    seed: int = Option(TimingRequest.seed, "--seed", help="Root seed."),
    split: str = Option(split_text(TimingRequest.split), "--split", metavar="L:POLICY,...", help="map_size:policy "
                        "pairs for the per-step split (random at 100 m passes 2000 poses)."),
    bucket: int = Option(TimingRequest.bucket, "--bucket", metavar="POSES", help="Poses per bucket of the split."),
    json_out: Optional[Path] = Option(TimingRequest.json, "--json", metavar="FILE", help="Also write the figures as "
                                      "JSON to FILE."),
    decisions: Optional[list[str]] = Option(None, "--decisions", metavar="MODEL=L1,L2", help="Instead: a learned "
                                            "policy's decision-time split at these map sizes, e.g. gnn=40,100 "
                                            "(repeatable; --gcn L1,L2 and --gnn L1,L2 for short)."),
    gcn: Optional[str] = Option(None, "--gcn", metavar="L1,L2", hidden=True),
    gnn: Optional[str] = Option(None, "--gnn", metavar="L1,L2", hidden=True),
    gcn_trials: int = Option(TimingRequest.gcn_trials, "--gcn-trials", help="Trials per map size of --decisions."),
    weights: Optional[Path] = Option(TimingRequest.weights, "--weights", metavar="FILE.pt", help="The learned "
                                     "policy's weights (default: the shipped ones)."),
    against: Optional[Path] = Option(TimingRequest.against, "--against", metavar="DIR", help="Also time the splits "
                                     "with the checkout DIR's code, interleaved, and print the ratios."),
    pairs: int = Option(TimingRequest.pairs, "--pairs", metavar="N", help="With --against: N trials each, the "
                        "order alternating, and the median ratio."),
) -> None:
    """Time the science core: whole trials, the split of a step, the learned policies' decision
    (bench/tools/timing.py; timings of this machine, never asserted)."""
    from bench.parse import parse_decisions, parse_pairs
    from bench.tools.timing import time_core  # first: it pins the threads before numpy is imported

    request = TimingRequest(profile, trials, seed, tuple(parse_pairs(split, "--split")), bucket, json_out,
                            parse_decisions(decisions, {"gcn": gcn, "gnn": gnn}), gcn_trials, weights, against,
                            pairs)
    time_core(request, echo=echo)


@app.command()
def export(run_dir: Path = Argument(..., metavar="RUN_DIR", help="A run folder."),
           fmt: str = Option("tum", "--format", help="Trajectory format: tum."),
           out: Path = Option(..., "--out", help="Folder to write the trajectories into.")) -> None:
    """Estimated and true trajectories of every finished trial, for SLAM evaluation tools (evo)."""
    from bench.export import export_run

    echo(f"wrote {len(export_run(run_dir, out, fmt))} files under {out}")


@app.command("status")
def run_status(run_dir: Path = Argument(..., metavar="RUN_DIR", help="A run folder.")) -> None:
    """The state of a run folder (done, running, failed, left), read without touching it."""
    from bench.store import status_lines

    for line in status_lines(run_dir):
        echo(line)


@app.command("policies")
def list_policies() -> None:
    """List the registered policies (built-ins and plugins) and where each comes from."""
    from explore.registry import describe_source, policy_names

    shell.load_plugins()
    width = max(len(n) for n in policy_names())
    for p in policy_names():
        echo(f"{p:<{width}}  {describe_source(p)}")


if __name__ == "__main__":  # python -m bench.cli
    sys.exit(app())
