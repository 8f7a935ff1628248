"""The ``explore-bench`` command line: a thin shell over the library functions of bench.

Errors: every ``bench.errors.BenchError`` raised by a command is caught once, here
(``BenchGroup.main``), and printed as one line ``explore-bench: error: ...`` with its exit code;
so are the command line's own usage errors (an unknown option, a missing argument). Exit codes:
0 everything done; 1 some trial failed (the others ran; see the manifest) or the disk filled up;
2 bad input (one line on stderr, nothing written or overwritten); 130, 143, 129 interrupted by
SIGINT, SIGTERM, SIGHUP (resume with the same command and ``--name``).

Heavy modules (gtsam, numba, torch, pyarrow, matplotlib) are imported only inside the commands that
need them, so ``--help``, ``policies`` and ``view`` start fast.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from enum import StrEnum
from pathlib import Path
from typing import Any, NoReturn, Optional

import typer
from rich.console import Console
from typer.core import TyperGroup

from bench.errors import BenchError
from bench.learn.requests import DaggerConfig, DatasetRequest, DatasetSpec, TrainRequest, train_request
from bench.parse import MAX_SEED
from bench.progress import PROGRESS_INTERVAL_S, bar
from bench.reference import ReferenceRequest
from bench.report.spec import MARGIN as REPORT_MARGIN
from bench.report.spec import Style as ReportStyle
from bench.reproduce import ReproduceRequest
from bench.requests import ExecutorRequest, build, field_default
from bench.run_request import MAX_TRIALS, RunOptions, parse_map_sizes, parse_policies
from bench.tools.requests import TimingRequest, split_text
from explore.training_config import GnnTrainConfig, TrainConfig

PROG = "explore-bench"


class Profile(StrEnum):
    """The constants profiles of explore.config (kept equal by a test)."""

    paper = "paper"
    lab = "lab"


class ExecutorName(StrEnum):
    serial = "serial"
    local = "local"
    ray = "ray"


class EMMode(StrEnum):
    belief = "belief"
    oracle = "oracle"


class BenchGroup(TyperGroup):
    """The command group whose ``main`` turns every BenchError and every usage error of the
    command line into one line on stderr and its exit code."""

    def main(self, args: Sequence[str] | None = None, prog_name: str | None = None, complete_var: str | None = None,
             standalone_mode: bool = True, windows_expand_args: bool = True, **extra: Any) -> Any:
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False,
                              windows_expand_args=windows_expand_args, **extra)
        except typer.Abort:
            code = _report("aborted", 130)
        except typer.TyperException as exc:  # usage errors of the command line itself (typer's click)
            if type(exc).__name__ == "NoArgsIsHelpError":  # the help was printed: a usage error all the same
                if standalone_mode:
                    sys.exit(2)
                return 2
            ctx = getattr(exc, "ctx", None)
            hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
            message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
            code = _report(message + hint, int(getattr(exc, "exit_code", 2)))
        except BenchError as exc:
            code = _report(str(exc), exc.exit_code)
        else:
            code = rv if isinstance(rv, int) else 0
        if standalone_mode:
            sys.exit(code)
        return code


def _report(message: str, code: int) -> int:
    typer.echo(f"{PROG}: error: {' '.join(message.split())}", err=True)
    return code


app = typer.Typer(name=PROG, cls=BenchGroup, add_completion=True, no_args_is_help=True,
                  pretty_exceptions_enable=False,
                  help="Benchmark robot exploration policies under SLAM uncertainty (Chen et al., ISRR 2019).")


def _fail(message: str, code: int = 2) -> NoReturn:
    raise BenchError(message, code)


def _version(value: bool) -> None:
    if value:
        from bench.files import project_version

        typer.echo(f"{PROG} {project_version()}")
        raise typer.Exit(0)


def quiet_native_logs() -> None:
    """Rerun's native (Rust) log lines, such as the file sink's ERROR on a full disk, would come
    before the one error line the CLI prints, with colour codes even into a log file: off unless the
    user sets ``RUST_LOG``, and no colour when stderr is no terminal. Set before rerun is imported
    (the commands import it lazily) and inherited by the workers."""
    os.environ.setdefault("RUST_LOG", "off")
    if not sys.stderr.isatty():
        os.environ.setdefault("NO_COLOR", "1")


@app.callback(context_settings={"help_option_names": ["-h", "--help"]})
def main(ctx: typer.Context,
         version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="Print the version and exit.")) -> None:
    """Benchmark robot exploration policies under SLAM uncertainty (Chen et al., ISRR 2019)."""
    if ctx.invoked_subcommand != "view":  # the viewer's own messages stay
        quiet_native_logs()


@app.command()
def run(
    ctx: typer.Context,
    trials: int = typer.Option(RunOptions.trials, "--trials", min=1, max=MAX_TRIALS,
                               help="Trials (seeded worlds) per map size."),
    policies: Optional[str] = typer.Option(None, "--policies", metavar="P1,P2",
                                           help="Comma-separated policies (default: the paper's, nearest, random, "
                                                "em, gcn, gnn; all: every registered one, plugins included)."),
    map_sizes: str = typer.Option(",".join(f"{s:g}" for s in RunOptions.map_sizes), "--map-sizes", metavar="L1,L2",
                                  help="Comma-separated map sides, metres."),
    profile: Profile = typer.Option(Profile(RunOptions.profile), "--profile",
                                    help="Constants profile (explore/config.py)."),
    seed: int = typer.Option(RunOptions.seed, "--seed", min=0, max=MAX_SEED - 1, help="Root seed of the whole run."),
    out: Path = typer.Option(RunOptions.out, "--out", help="Folder that holds run folders."),
    name: Optional[str] = typer.Option(RunOptions.name, "--name", help="Run folder name (default: "
                                       "run-<timestamp>). An existing folder of the same request is resumed."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1,
                                          help="Worker processes (default: number of cores; with ray, every CPU "
                                          "of the cluster)."),
    executor: ExecutorName = typer.Option(ExecutorName(field_default(RunOptions, "executor").executor), "--executor",
                                          help="local (process pool), serial (this process) or ray (the ray "
                                               "extra)."),
    address: Optional[str] = typer.Option(None, "--address", metavar="auto|HOST:PORT",
                                          help="Ray cluster for --executor ray (default: start a local Ray)."),
    record: bool = typer.Option(RunOptions.record, "--record/--no-record",
                                help="Write a Rerun .rrd per trial and policy."),
    em_mode: Optional[EMMode] = typer.Option(RunOptions.em_mode, "--em-mode",
                                             help="EM forward simulation (default: the profile's)."),
    weights: Optional[Path] = typer.Option(RunOptions.weights, "--weights", metavar="PATH",
                                           help="Weights of the learned policy (default: the ones shipped for the "
                                                "profile)."),
    policy_arg: Optional[list[str]] = typer.Option(None, "--policy-arg", metavar="NAME.KEY=VALUE",
                                                   help="An argument of policy NAME's factory (repeatable), e.g. "
                                                        "em.alpha_start=3."),
    policy_alias: Optional[list[str]] = typer.Option(None, "--policy-alias", metavar="ALIAS=POLICY",
                                                     help="Run POLICY under the name ALIAS too (repeatable), e.g. "
                                                          "em-a3=em with --policy-arg em-a3.alpha_start=3."),
    set_: Optional[list[str]] = typer.Option(None, "--set", metavar="SECTION.FIELD=VALUE",
                                             help="Change one config field over the profile (repeatable), e.g. "
                                                  "sensor.max_range=8 (explore/config.py; angles in radians)."),
    config_file: Optional[Path] = typer.Option(RunOptions.config_file, "--config", metavar="FILE.toml",
                                               help="Config sections over the profile (\\[sensor] max_range = 8); "
                                                    "--set wins."),
    progress_interval: float = typer.Option(PROGRESS_INTERVAL_S, "--progress-interval", metavar="SECONDS", min=1.0,
                                            help="Without a terminal: print a progress line this often."),
    json_out: bool = typer.Option(False, "--json", help="Print the final summary as JSON on stdout."),
    reference_results: Optional[str] = typer.Option(None, "--reference-results", metavar="NAME|DIR",
                                                    help="Run on the worlds and conditions of these reference "
                                                         "results (shipped name or folder), after a spot-check, and "
                                                         "report paired against every policy in them."),
    trial_timeout: Optional[float] = typer.Option(None, "--trial-timeout", metavar="SECONDS",
                                                  help="Stop a trial after this many seconds, record it failed "
                                                       "and go on (0: no limit; default: 30 minutes, "
                                                       "bench.run_request.RunOptions)."),
    allow_code_change: bool = typer.Option(RunOptions.allow_code_change, "--allow-code-change",
                                           help="Resume or grow a run although a policy's code changed (the "
                                                "change is recorded in the manifest)."),
    live: bool = typer.Option(RunOptions.live, "--live", help="Stream every running trial to a Rerun viewer "
                              "(native if one can start, else a web viewer whose URL is printed once)."),
) -> None:
    """Run every policy on the same seeded trials; write recordings, tables and a manifest."""
    from bench.parse import parse_aliases, parse_assignments
    from bench.runner import run_and_print

    pairing = None
    if reference_results is not None:  # the reference fixes what the command line leaves out
        from bench.reference import pair_with

        given = {n: getattr(ctx.get_parameter_source(n), "name", None) == "COMMANDLINE"
                 for n in ("trials", "map_sizes", "profile", "seed")}
        pairing = pair_with(reference_results, profile=profile.value if given["profile"] else None,
                            trials=trials if given["trials"] else None,
                            map_sizes=map_sizes if given["map_sizes"] else None, seed=seed if given["seed"] else None)
        trials, map_sizes, seed = pairing.part.trials, pairing.map_sizes, pairing.part.seed
        profile = Profile(pairing.part.profile)
    options = build(
        RunOptions, trials=trials, policies=parse_policies(policies), map_sizes=parse_map_sizes(map_sizes),
        profile=profile.value, seed=seed, out=out, name=name, executor=_executor(executor, workers, address),
        record=record, em_mode=em_mode.value if em_mode is not None else None, weights=weights,
        policy_args=parse_assignments(policy_arg, "--policy-arg", "NAME"), policy_aliases=parse_aliases(policy_alias),
        sets=parse_assignments(set_, "--set", "SECTION"), config_file=config_file, trial_timeout=trial_timeout,
        allow_code_change=allow_code_change, live=live)
    outcome = run_and_print(options, pairing=pairing, progress_interval=progress_interval, json_out=json_out,
                            echo=lambda line, err=False: typer.echo(line, err=err))
    if outcome.failed:
        raise typer.Exit(1)


@app.command()
def compare(run_a: Path = typer.Argument(..., help="A run folder."),
            run_b: Path = typer.Argument(..., help="Another run folder."),
            rtol: float = typer.Option(0.0, "--rtol", min=0.0, help="Relative tolerance for floating-point values."),
            atol: float = typer.Option(0.0, "--atol", min=0.0, help="Absolute tolerance for floating-point values.")
            ) -> None:
    """Check that two runs have identical tables (every column except wall-clock times). Exit 0
    identical, 1 they differ, 2 a run cannot be read."""
    from bench.tools.determinism import compare_lines

    notes, diffs, same = compare_lines(run_a, run_b, rtol=rtol, atol=atol)
    for line in notes:
        typer.echo(line, err=True)
    for line in diffs:
        typer.echo(line)
    if diffs:
        raise typer.Exit(1)
    typer.echo(same)


def _executor_options(what: str) -> dict[str, Any]:
    """``--workers``, ``--executor``, ``--address`` (an ``ExecutorRequest``; None: its defaults)."""
    return {"workers": typer.Option(None, "--workers", metavar="K", help=f"{what} processes (default: cores)."),
            "executor": typer.Option(None, "--executor", help="Executor (default: serial for one worker, else local)."),
            "address": typer.Option(None, "--address", metavar="auto|HOST:PORT",
                                    help="Ray cluster for --executor ray (default: start a local Ray).")}


_EXEC = _executor_options("Worker")
_ROLLOUT = _executor_options("gnn: rollout")


def _executor(executor: ExecutorName | None, workers: int | None, address: str | None) -> ExecutorRequest:
    return ExecutorRequest(executor.value if executor is not None else None, workers, address)


@app.command()
def dataset(
    out: Path = typer.Argument(DatasetRequest.out, help="Dataset folder (created; resumed)."),
    maps: int = typer.Option(DatasetRequest.maps, "--maps", metavar="N", help="Training maps (EM-teacher trials)."),
    map_size: float = typer.Option(DatasetSpec.map_size, "--map-size", help="Map side, metres."),
    profile: Profile = typer.Option(Profile(DatasetSpec.profile), "--profile",
                                    help="Constants profile (explore/config.py)."),
    seed: int = typer.Option(DatasetSpec.seed, "--seed",
                             help="Root seed of the training domain (never an evaluation seed)."),
    workers: Optional[int] = _EXEC["workers"],
    executor: Optional[ExecutorName] = _EXEC["executor"],
    address: Optional[str] = _EXEC["address"],
) -> None:
    """Run the EM teacher on training maps and store graphs, rewards and labels for the GCN."""
    from bench.learn.dataset import make_dataset

    request = DatasetRequest(out, maps, DatasetSpec(profile.value, map_size, seed),
                             _executor(executor, workers, address))
    with bar("maps", "decisions {task.fields[decisions]}", maps, decisions=0) as update:
        result = make_dataset(request, lambda done, total, decisions: update(completed=done, decisions=decisions))
    typer.echo(f"dataset folder: {out} ({result.generated} maps generated now, {result.decisions} decisions)")
    for index, error in result.failed:
        typer.echo(f"failed: map {index}: {error}", err=True)
    if result.failed:
        raise typer.Exit(1)


@app.command()
def train(
    data: Path = typer.Argument(..., help="A dataset folder made by `explore-bench dataset`."),
    model: str = typer.Option(TrainRequest.model, "--model",
                              help="gcn (the paper's GCN) or gnn (message passing + DAgger)."),
    weights: Optional[Path] = typer.Option(None, "--weights", metavar="FILE.pt",
                                           help="Weight file to write (default recordings/<model>/<model>.pt); "
                                                "`run --weights` reads it."),
    old_out: Optional[Path] = typer.Option(None, "--out", hidden=True,
                                           help="The former name of --weights (a file, unlike every other --out)."),
    rounds: int = typer.Option(TrainConfig.rounds, "--rounds", help="gcn: rounds, a new random batch of graphs each."),
    batch_graphs: Optional[int] = typer.Option(None, "--batch-graphs", help="Graphs (decisions) per batch (gcn "
                                               f"{TrainConfig.batch_graphs}, gnn {GnnTrainConfig.batch_decisions})."),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="gcn: steps per batch "
                                         f"({TrainConfig.epochs_per_round}); gnn: epochs of the first fit "
                                         f"({GnnTrainConfig.epochs})."),
    lr: Optional[float] = typer.Option(None, "--lr", help=f"Adam learning rate (gcn {TrainConfig.lr:g}, gnn "
                                       f"{GnnTrainConfig.lr:g})."),
    hidden: Optional[int] = typer.Option(None, "--hidden", help=f"Hidden units (gcn {TrainConfig.hidden}, gnn "
                                         f"{GnnTrainConfig.hidden})."),
    loss_nodes: str = typer.Option(TrainConfig.loss_nodes, "--loss-nodes",
                                   help="gcn: all (labels of poses/landmarks are 0) or frontiers."),
    dagger_rounds: int = typer.Option(DaggerConfig.rounds, "--dagger-rounds",
                                      help="gnn: DAgger rounds after the teacher fit."),
    dagger_maps: int = typer.Option(DaggerConfig.maps_per_round, "--dagger-maps",
                                    help="gnn: fresh training maps rolled out per round."),
    dagger_sizes: Optional[str] = typer.Option(None, "--dagger-sizes", metavar="L[:MAPS],...",
                                               help="gnn: mixed-size DAgger, the map sides of every round and "
                                                    "their maps (default --dagger-maps), e.g. 40,60:30,100:15 "
                                                    "(default: the dataset's size only)."),
    beta: float = typer.Option(DaggerConfig.beta, "--beta",
                               help="gnn: teacher-control probability of round 1 (falls to 0)."),
    epochs_warm: int = typer.Option(GnnTrainConfig.epochs_warm, "--epochs-warm",
                                    help="gnn: epochs on all data after each round."),
    critical_weight: float = typer.Option(GnnTrainConfig.critical_weight, "--critical-weight",
                                          help="gnn: loss weight of a decision in which EM rejects the nearest "
                                               "frontier."),
    stake_weight: float = typer.Option(GnnTrainConfig.stake_weight, "--stake-weight",
                                       help="gnn: weigh a decision by 1 + this x (what the nearest frontier loses "
                                            "there) / (median reward span); 0: all alike."),
    tau: float = typer.Option(GnnTrainConfig.tau, "--tau",
                              help="gnn: target temperature, q ∝ exp(normalised EM reward / tau)."),
    workers: Optional[int] = _ROLLOUT["workers"],
    executor: Optional[ExecutorName] = _ROLLOUT["executor"],
    address: Optional[str] = _ROLLOUT["address"],
    heldout: float = typer.Option(TrainRequest.heldout_fraction, "--heldout",
                                  help="Fraction of maps held out for evaluation."),
    seed: Optional[int] = typer.Option(None, "--seed", help=f"Training seed ({TrainConfig.seed})."),
    chosen_on: str = typer.Option(TrainRequest.chosen_on, "--chosen-on", metavar="TEXT",
                                  help="gnn: what these settings were chosen on, for the model card "
                                       "(validation trials: root seed 1000, never a reported seed)."),
) -> None:
    """Train a learned policy on a dataset; write weights and a model card (gcn: the paper's schedule
    by default; gnn: a teacher fit and DAgger rounds, resumed from <out stem>.dagger/ when run again).
    Defaults come from bench.learn.requests (TrainRequest, DaggerConfig) and
    explore.training_config (TrainConfig, GnnTrainConfig); an impossible value is refused (exit 2)."""
    from bench.learn.train import train as run_training
    from bench.parse import parse_sizes

    if old_out is not None:
        if weights is not None:
            _fail("--out is the former name of --weights; give only --weights")
        typer.echo("note: train --out is now --weights (--out names a folder in every other command)", err=True)
        weights = old_out
    sizes = parse_sizes(dagger_sizes, dagger_maps) if dagger_sizes is not None else None
    request = train_request(
        data, model, weights, dict(batch_graphs=batch_graphs, epochs=epochs, lr=lr, hidden=hidden, seed=seed),
        gcn=dict(rounds=rounds, loss_nodes=loss_nodes),
        gnn=dict(epochs_warm=epochs_warm, tau=tau, critical_weight=critical_weight, stake_weight=stake_weight),
        dagger=dict(rounds=dagger_rounds, maps_per_round=dagger_maps, beta=beta, sizes=sizes,
                    executor=_executor(executor, workers, address)), heldout=heldout, chosen_on=chosen_on)
    with bar("{task.fields[stage]}", "{task.fields[info]}", None, stage=model, info="") as update:
        result = run_training(request, lambda stage, done, total, info: update(completed=done, total=total,
                                                                               stage=stage, info=info))
    for line in result.lines():
        typer.echo(line)


@app.command()
def report(
    run_dirs: list[Path] = typer.Argument(..., metavar="RUN_DIR...", help="Run folders (same seed and profile)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Report folder (default: <first RUN_DIR>/report)."),
    rrd: bool = typer.Option(True, "--rrd/--no-rrd", help="Also write the aggregated curves to report.rrd."),
    figure_width: float = typer.Option(ReportStyle.width_in, "--figure-width", metavar="INCHES",
                                       help="Figure width (default: 7.16, an IEEE two-column text width; "
                                            "3.5: one column)."),
    font_size: float = typer.Option(ReportStyle.font_size, "--font-size", metavar="PT",
                                    help="Base font size of the figures."),
    reference: Optional[str] = typer.Option(None, "--reference", metavar="POLICY",
                                            help="Policy of the paired comparisons (default: em if present, else "
                                                 "the first policy)."),
    margin: float = typer.Option(REPORT_MARGIN, "--margin", metavar="FRACTION",
                                 help="Equivalence margin of the paired TOST, a fraction of the reference's mean."),
    log_y: bool = typer.Option(ReportStyle.log_y, "--log-y/--linear-y",
                               help="Fig. 6 (final uncertainty by map size) on a log y axis."),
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
    typer.echo(f"report folder: {result.out} ({len(result.files)} files; summary {result.out / 'summary.md'})")


reference_app = typer.Typer(no_args_is_help=True, help="Reference results: build them from run folders, show them.")
app.add_typer(reference_app, name="reference")


@reference_app.command("build")
def reference_build(
    run_dirs: list[Path] = typer.Argument(..., metavar="RUN_DIR...",
                                          help="Finished run folders (any profiles; those of one profile must "
                                               "describe the same worlds)."),
    name: str = typer.Option(..., "--name", help="The reference's name, e.g. paper-v1."),
    out: Optional[Path] = typer.Option(ReferenceRequest.out, "--out",
                                       help="Folder to write <name>/ into (default: bench/references, shipped with "
                                            "the package)."),
) -> None:
    """Build a reference (compact per-trial results with checksums) that `run --reference-results`
    pairs new policies against."""
    from bench.reference import build_reference

    ref = build_reference(ReferenceRequest(tuple(run_dirs), name, out), argv=["explore-bench", *sys.argv[1:]])
    for line in ref.lines():
        typer.echo(line)


@reference_app.command("show")
def reference_show(spec: str = typer.Argument(..., metavar="NAME|DIR", help="A shipped reference or its folder.")
                   ) -> None:
    """What a reference holds; its checksums are checked."""
    from bench.reference import load_reference

    for line in load_reference(spec).lines():
        typer.echo(line)


@app.command()
def reproduce(
    which: str = typer.Argument(..., metavar="paper|lab|PLAN.toml", help="The plan: paper, lab, or a plan file."),
    trials: Optional[int] = typer.Option(ReproduceRequest.trials, "--trials",
                                         help="At most N trials per run: a quick partial check (default: the plan's)."),
    out: Path = typer.Option(ReproduceRequest.out, "--out", help="Folder of the run folders and <plan>-report/."),
    workers: Optional[int] = _EXEC["workers"],
    executor: ExecutorName = typer.Option(ExecutorName(field_default(ReproduceRequest, "executor").executor),
                                          "--executor", help="local, serial or ray."),
    address: Optional[str] = _EXEC["address"],
    committed: Optional[Path] = typer.Option(ReproduceRequest.committed, "--committed", metavar="DIR",
                                             help="Committed report to compare with (default: the plan's)."),
    progress_interval: float = typer.Option(PROGRESS_INTERVAL_S, "--progress-interval", metavar="SECONDS", min=1.0,
                                            help="Without a terminal: print a progress line this often."),
    json_out: bool = typer.Option(False, "--json", help="Print the comparison as JSON on stdout."),
) -> None:
    """Every run of a published experiment (docs/reproducing.md), its report, and a comparison with
    the committed numbers: exit 0 when everything agrees, 1 with the differences listed."""
    from bench.progress import RunProgress
    from bench.reproduce import reproduce

    request = ReproduceRequest(which, trials, out, _executor(executor, workers, address), committed)
    err = Console(stderr=True)
    note = lambda line: err.print(line, soft_wrap=True, markup=False, highlight=False)
    with RunProgress(err, interval_s=progress_interval) as progress:
        result = reproduce(request, progress=progress, note=note)
    for line in [result.to_json()] if json_out else result.lines():
        typer.echo(line)
    if not result.ok:
        raise typer.Exit(1)


@app.command()
def view(
    run_dir: Path = typer.Argument(..., metavar="RUN_DIR", help="A run folder (made by `explore-bench run`)."),
    map_size: Optional[float] = typer.Option(None, "--map-size", metavar="M",
                                             help="Map side, metres (default: the run's smallest)."),
    trial: Optional[int] = typer.Option(None, "--trial", metavar="K", min=0,
                                        help="Trial index (default: the lowest)."),
    policy: Optional[list[str]] = typer.Option(None, "--policy", metavar="P",
                                               help="A policy to open (repeat, or comma-separate) "
                                                    "(default: every policy of the trial)."),
    web: bool = typer.Option(False, "--web", help="Serve the web viewer even where a native one could start."),
    web_port: Optional[int] = typer.Option(None, "--web-port", metavar="P", min=1, max=65535,
                                           help="Web viewer page port (default: 9090 if free, else any)."),
    grpc_port: Optional[int] = typer.Option(None, "--grpc-port", metavar="Q", min=1, max=65535,
                                            help="Port the recordings are served on "
                                                 "(default: 9876 if free, else any)."),
    screenshot: Optional[Path] = typer.Option(None, "--screenshot", metavar="PNG",
                                              help="Instead: serve, screenshot the viewer in headless "
                                                   "Chromium (see .ci/install-viewer), write PNG, stop."),
) -> None:
    """Open one trial's recordings in the Rerun viewer (native, or the web viewer on 127.0.0.1)."""
    from bench import viewer

    sel = viewer.select(run_dir, map_size, trial, policy)
    viewer.check_options(web_port, grpc_port, screenshot)
    for note in sel.notes:
        typer.echo(note, err=True)
    typer.echo(f"opening {sel.describe()}", err=True)
    if screenshot is not None:
        try:
            shot = viewer.screenshot(list(sel.files), screenshot)
        except RuntimeError as exc:
            typer.echo(f"explore-bench: {exc}", err=True)
            raise typer.Exit(1) from None
        typer.echo(f"screenshot: {screenshot} ({shot.seconds:.0f} s until the viewer showed the recording)")
        return
    code = viewer.open_recordings(list(sel.files), web=web, web_port=web_port,
                                  grpc_port=grpc_port, echo=typer.echo,
                                  note=lambda line: typer.echo(line, err=True))
    if code:
        raise typer.Exit(code)


@app.command()
def timing(
    profile: str = typer.Option(TimingRequest.profile, "--profile", help="Constants profile (explore/config.py)."),
    trials: int = typer.Option(TimingRequest.trials, "--trials", help="Whole 40 m nearest trials for the median."),
    seed: int = typer.Option(TimingRequest.seed, "--seed", help="Root seed."),
    split: str = typer.Option(split_text(TimingRequest.split), "--split", metavar="L:POLICY,...",
                              help="map_size:policy pairs for the per-step split (random at 100 m passes 2000 "
                                   "poses)."),
    bucket: int = typer.Option(TimingRequest.bucket, "--bucket", metavar="POSES",
                               help="Poses per bucket of the per-step split."),
    json_out: Optional[Path] = typer.Option(TimingRequest.json, "--json", metavar="FILE",
                                            help="Also write the figures as JSON to FILE."),
    gcn: Optional[str] = typer.Option(None, "--gcn", metavar="L1,L2",
                                      help="Instead: the GCN decision-time split at these map sizes, e.g. 40,100."),
    gnn: Optional[str] = typer.Option(None, "--gnn", metavar="L1,L2",
                                      help="Instead: the gnn decision-time split at these map sizes, e.g. 40,100."),
    gcn_trials: int = typer.Option(TimingRequest.gcn_trials, "--gcn-trials", help="Trials per map size of --gcn "
                                   "and --gnn."),
    weights: Optional[Path] = typer.Option(TimingRequest.weights, "--weights", metavar="FILE.pt",
                                           help="GCN or gnn weights (default: the shipped ones)."),
    against: Optional[Path] = typer.Option(TimingRequest.against, "--against", metavar="DIR",
                                           help="Also time the splits with the checkout DIR's code, interleaved, "
                                                "and print the ratios."),
) -> None:
    """Time the science core: whole trials, the split of a step, the learned policies' decision
    (bench/tools/timing.py; timings of this machine, never asserted)."""
    from bench.parse import parse_pairs, parse_sizes_list
    from bench.tools.timing import time_core  # first: it pins the threads before numpy is imported

    request = TimingRequest(profile, trials, seed, tuple(parse_pairs(split, "--split")), bucket, json_out,
                            parse_sizes_list(gcn, "--gcn") if gcn else (), gcn_trials,
                            parse_sizes_list(gnn, "--gnn") if gnn else (), weights, against)
    time_core(request, echo=typer.echo)


@app.command()
def export(run_dir: Path = typer.Argument(..., metavar="RUN_DIR", help="A run folder."),
           fmt: str = typer.Option("tum", "--format", help="Trajectory format: tum."),
           out: Path = typer.Option(..., "--out", help="Folder to write the trajectories into.")) -> None:
    """Estimated and true trajectories of every finished trial, for SLAM evaluation tools (evo)."""
    from bench.export import export_run

    files = export_run(run_dir, out, fmt)
    typer.echo(f"wrote {len(files)} files under {out}")


@app.command("status")
def run_status(run_dir: Path = typer.Argument(..., metavar="RUN_DIR", help="A run folder.")) -> None:
    """The state of a run folder (done, running, failed, left), read without touching it."""
    from bench.store import status_lines

    for line in status_lines(run_dir):
        typer.echo(line)


@app.command("policies")
def list_policies() -> None:
    """List the registered policies (built-ins and plugins) and where each comes from."""
    from bench.worker import PluginError, load_plugins
    from explore.registry import describe_source, policy_names

    try:
        load_plugins()
    except PluginError as exc:
        _fail(f"cannot load a plugin: {exc}")
    names = policy_names()
    width = max(len(n) for n in names)
    for p in names:
        typer.echo(f"{p:<{width}}  {describe_source(p)}")


if __name__ == "__main__":  # python -m bench.cli
    sys.exit(app())
