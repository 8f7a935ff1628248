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

import math
import sys
from collections.abc import Sequence
from enum import StrEnum
from pathlib import Path
from typing import Any, Optional

import typer
from rich.console import Console
from typer.core import TyperGroup

from bench.errors import BenchError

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


def _fail(message: str, code: int = 2) -> None:
    raise BenchError(message, code)


def _version(value: bool) -> None:
    if value:
        from bench.files import project_version

        typer.echo(f"{PROG} {project_version()}")
        raise typer.Exit(0)


@app.callback(context_settings={"help_option_names": ["-h", "--help"]})
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="Print the version and exit.")) -> None:
    """Benchmark robot exploration policies under SLAM uncertainty (Chen et al., ISRR 2019)."""


@app.command()
def run(
    trials: int = typer.Option(2, "--trials", min=1, max=100_000, help="Trials (seeded worlds) per map size."),
    policies: Optional[str] = typer.Option(None, "--policies", metavar="P1,P2",
                                           help="Comma-separated policies (default: the paper's, nearest, random, "
                                                "em, gcn, gnn; all: every registered one, plugins included)."),
    map_sizes: str = typer.Option("40", "--map-sizes", metavar="L1,L2", help="Comma-separated map sides, metres."),
    profile: Profile = typer.Option(Profile.paper, "--profile", help="Constants profile (explore/config.py)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**63 - 1, help="Root seed of the whole run."),
    out: Path = typer.Option(Path("recordings"), "--out", help="Folder that holds run folders."),
    name: Optional[str] = typer.Option(None, "--name", help="Run folder name (default: run-<timestamp>). "
                                       "An existing folder of the same request is resumed."),
    workers: Optional[int] = typer.Option(None, "--workers", min=1,
                                          help="Worker processes (default: number of cores; with ray, every CPU "
                                          "of the cluster)."),
    executor: ExecutorName = typer.Option(ExecutorName.local, "--executor",
                                          help="local (process pool), serial (this process) or ray (the ray "
                                               "extra)."),
    address: Optional[str] = typer.Option(None, "--address", metavar="auto|HOST:PORT",
                                          help="Ray cluster for --executor ray (default: start a local Ray)."),
    record: bool = typer.Option(True, "--record/--no-record", help="Write a Rerun .rrd per trial and policy."),
    em_mode: Optional[EMMode] = typer.Option(None, "--em-mode",
                                             help="EM forward simulation (default: the profile's)."),
    weights: Optional[Path] = typer.Option(None, "--weights", metavar="PATH",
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
    config_file: Optional[Path] = typer.Option(None, "--config", metavar="FILE.toml",
                                               help="Config sections over the profile (\\[sensor] max_range = 8); "
                                                    "--set wins."),
    progress_interval: float = typer.Option(30.0, "--progress-interval", metavar="SECONDS", min=1.0,
                                            help="Without a terminal: print a progress line this often."),
    json_out: bool = typer.Option(False, "--json", help="Print the final summary as JSON on stdout."),
    trial_timeout: Optional[float] = typer.Option(None, "--trial-timeout", metavar="SECONDS",
                                                  help="Stop a trial after this many seconds, record it failed "
                                                       "and go on (0: no limit; default: 30 minutes, "
                                                       "bench.runner.RunPlan)."),
    allow_code_change: bool = typer.Option(False, "--allow-code-change",
                                           help="Resume or grow a run although a policy's code changed (the "
                                                "change is recorded in the manifest)."),
) -> None:
    """Run every policy on the same seeded trials; write recordings, tables and a manifest."""
    from bench.progress import RunProgress
    from bench.runner import execute, plan_run, release, start_executor

    plan = plan_run(trials=trials, policies=policies, map_sizes=map_sizes, profile=profile.value, seed=seed,
                    out=out, name=name, workers=workers, executor=executor.value, record=record,
                    em_mode=em_mode.value if em_mode is not None else None, weights=weights, address=address,
                    policy_args=policy_arg, policy_aliases=policy_alias, sets=set_, config_file=config_file,
                    trial_timeout=trial_timeout, allow_code_change=allow_code_change)
    # a local Ray, or the connection to the cluster at --address, before anything is written
    pool = start_executor(plan, on_start=lambda what: typer.echo(what, err=True))
    err = Console(stderr=True)
    for note in plan.notes:
        err.print(note, soft_wrap=True, markup=False, highlight=False)
    with RunProgress(err, interval_s=progress_interval, where=str(plan.path)) as progress:
        try:
            outcome = execute(plan, on_event=progress.on_event, on_plan=progress.on_plan, executor=pool)
        finally:
            release(plan)
    for key in outcome.redone:
        err.print(f"redone: {key} (its files were missing or damaged)", soft_wrap=True, markup=False,
                  highlight=False)
    for r in outcome.failed:
        typer.echo(f"failed: {r.spec.label}: {r.error}", err=True)
    if json_out:
        import json

        from bench.runner import policy_summary

        rows = [{k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in r.items()}
                for r in policy_summary(plan.path)]
        typer.echo(json.dumps({"run_folder": str(plan.path), "status": outcome.status,
                               "failed": [{"trial": r.spec.label, "error": r.error} for r in outcome.failed],
                               "summary": rows}, indent=2, allow_nan=False))
    else:
        _print_summary(plan.path)
        typer.echo(f"run folder: {plan.path}")
    if outcome.failed:
        raise typer.Exit(1)


def _compact(v: float, sig: int = 3) -> str:
    """``sig`` significant digits without an exponent (220, 15.2, 0.0939)."""
    if v is None or not math.isfinite(v):
        return "-"
    if v == 0:
        return "0"
    mag = math.floor(math.log10(abs(v)))
    return f"{v:.0f}" if mag >= sig - 1 else f"{v:.{sig - 1 - mag}f}"


def _pm(row: dict, key: str) -> str:
    """mean±half-width of its 95 % interval (the mean alone under two trials)."""
    hw = row.get(f"{key}_ci")
    if hw is None or not math.isfinite(hw):
        return _compact(row[key])
    return f"{_compact(row[key])}±{_compact(hw, 2)}"


def _print_summary(run_dir: Path) -> None:
    """The table per map size and policy (the report's order), means with their 95 % t
    half-widths, compact enough for an 80-column terminal."""
    from rich import box
    from rich.table import Table

    from bench.runner import policy_summary

    table = Table(box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 0))
    for col in ("map", "policy", "done", "steps", "dist", "expl", "lm err", "lm unc", "pose unc", "dec ms"):
        table.add_column(col, justify="left" if col == "policy" else "right", no_wrap=col == "policy")
    last = None
    for r in policy_summary(run_dir):
        if last is not None and r["map_size"] != last:
            table.add_section()
        last = r["map_size"]
        table.add_row(f"{r['map_size']:g}", r["policy"], f"{r['done']}/{r['total']}", _compact(r["steps"]),
                      _pm(r, "distance"), _compact(r["explored"], 2), _compact(r["landmark_error"], 2),
                      _pm(r, "landmark_uncertainty"), _pm(r, "max_pose_uncertainty"), _compact(r["decision_ms"], 2))
    console = Console()
    console.print("Final values over the finished trials: mean±95 % t half-width. map, dist, lm err: m; lm unc: "
                  "m²; pose unc: m² + rad²; dec: decision time, ms", soft_wrap=False, markup=False, highlight=False)
    console.print(table)


@app.command()
def compare(run_a: Path = typer.Argument(..., help="A run folder."),
            run_b: Path = typer.Argument(..., help="Another run folder."),
            rtol: float = typer.Option(0.0, "--rtol", min=0.0, help="Relative tolerance for floating-point values."),
            atol: float = typer.Option(0.0, "--atol", min=0.0, help="Absolute tolerance for floating-point values.")
            ) -> None:
    """Check that two runs have identical tables (every column except wall-clock times). Exit 0
    identical, 1 they differ, 2 a run cannot be read."""
    from bench.store import has_tables
    from bench.tables import WALL_CLOCK_COLUMNS
    from bench.tools.determinism import compare_runs, version_differences

    for p in (run_a, run_b):
        if not has_tables(p):
            _fail(f"{p} holds no finished run tables")
    try:
        diffs = compare_runs(run_a, run_b, rtol=rtol, atol=atol)
    except (OSError, ValueError) as exc:  # pyarrow's errors derive from these
        _fail(f"cannot read the tables: {exc}")
    versions = version_differences(run_a, run_b)
    if versions:
        typer.echo(f"note: the runs were made with other versions: {'; '.join(versions)}", err=True)
    if diffs:
        for d in diffs:
            typer.echo(d)
        raise typer.Exit(1)
    within = f" within rtol {rtol:g}, atol {atol:g}" if rtol or atol else ""
    typer.echo(f"identical tables{within} (wall-clock columns {', '.join(sorted(WALL_CLOCK_COLUMNS))} not compared)")


@app.command()
def dataset(
    out: Path = typer.Argument(Path("recordings/datasets/paper40"), help="Dataset folder (created; resumed)."),
    maps: int = typer.Option(500, "--maps", metavar="N", min=1, max=1_000_000,
                             help="Training maps (EM-teacher trials)."),
    map_size: float = typer.Option(40.0, "--map-size", help="Map side, metres."),
    profile: Profile = typer.Option(Profile.paper, "--profile", help="Constants profile (explore/config.py)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**63 - 1,
                             help="Root seed of the training domain (never an evaluation seed)."),
    workers: Optional[int] = typer.Option(None, "--workers", metavar="K", min=1,
                                          help="Worker processes (default: cores)."),
    executor: Optional[ExecutorName] = typer.Option(None, "--executor",
                                                    help="Executor (default: serial for one worker, else local)."),
    address: Optional[str] = typer.Option(None, "--address", metavar="auto|HOST:PORT",
                                          help="Ray cluster for --executor ray (default: start a local Ray)."),
) -> None:
    """Run the EM teacher on training maps and store graphs, rewards and labels for the GCN."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from bench.executors import RAY_MISSING, available_cores, check_address, ray_available
    from bench.learn.dataset import DatasetSpec, generate
    from bench.parse import parse_int
    from explore.config import make_config

    profile_name = profile.value
    n_workers = available_cores() if workers is None else parse_int(workers, "--workers", 1, 4 * available_cores())
    executor_name = executor.value if executor is not None else None
    if address is not None and executor_name != "ray":
        _fail(f"--address is for --executor ray, not {executor_name or 'the default'}")
    if executor_name == "ray":
        if not ray_available():
            _fail(RAY_MISSING)
        if address is not None:
            try:
                check_address(address)
            except ValueError as exc:
                _fail(str(exc))
    try:
        make_config(profile_name, map_size)
    except ValueError as exc:
        _fail(f"invalid configuration: {exc}")
    err = Console(stderr=True)
    columns = (TextColumn("[bold]maps"), BarColumn(), MofNCompleteColumn(),
               TextColumn("decisions {task.fields[decisions]}"), TimeElapsedColumn())
    with Progress(*columns, console=err) as progress:
        task = progress.add_task("maps", total=maps, decisions=0)

        def prog(done: int, total: int, decisions: int) -> None:
            progress.update(task, completed=done, decisions=decisions)

        try:
            summary = generate(out, maps, DatasetSpec(profile_name, map_size, seed), n_workers, prog,
                               executor_name, address)
        except ValueError as exc:
            _fail(str(exc))
        except OSError as exc:
            _fail(f"cannot write {out}: {exc.strerror or exc}")
    typer.echo(f"dataset folder: {out} ({summary['generated']} maps generated now, "
               f"{summary['decisions_generated']} decisions)")
    for index, error in summary["failed"]:
        typer.echo(f"failed: map {index}: {error}", err=True)
    if summary["failed"]:
        raise typer.Exit(1)


@app.command()
def train(
    data: Path = typer.Argument(..., help="A dataset folder made by `explore-bench dataset`."),
    model: str = typer.Option("gcn", "--model", help="gcn (the paper's GCN) or gnn (message passing + DAgger)."),
    weights: Optional[Path] = typer.Option(None, "--weights", metavar="FILE.pt",
                                           help="Weight file to write (default recordings/<model>/<model>.pt); "
                                                "`run --weights` reads it."),
    old_out: Optional[Path] = typer.Option(None, "--out", hidden=True,
                                           help="The former name of --weights (a file, unlike every other --out)."),
    rounds: int = typer.Option(20, "--rounds", help="gcn: rounds, a new random batch of graphs each."),
    batch_graphs: Optional[int] = typer.Option(None, "--batch-graphs",
                                               help="Graphs (decisions) per batch (gcn 32, gnn 64)."),
    epochs: Optional[int] = typer.Option(None, "--epochs",
                                         help="gcn: steps per batch (500); gnn: epochs of the first fit (8)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (gcn 1e-3, gnn 2e-3)."),
    hidden: Optional[int] = typer.Option(None, "--hidden", help="Hidden units (gcn 1000, gnn 32)."),
    loss_nodes: str = typer.Option("all", "--loss-nodes",
                                   help="gcn: all (labels of poses/landmarks are 0) or frontiers."),
    dagger_rounds: int = typer.Option(3, "--dagger-rounds", help="gnn: DAgger rounds after the teacher fit."),
    dagger_maps: int = typer.Option(100, "--dagger-maps", help="gnn: fresh training maps rolled out per round."),
    beta: float = typer.Option(0.5, "--beta", help="gnn: teacher-control probability of round 1 (falls to 0)."),
    epochs_warm: int = typer.Option(3, "--epochs-warm", help="gnn: epochs on all data after each round."),
    critical_weight: float = typer.Option(1.0, "--critical-weight",
                                          help="gnn: loss weight of a decision in which EM rejects the nearest "
                                               "frontier."),
    stake_weight: float = typer.Option(10.0, "--stake-weight",
                                       help="gnn: weigh a decision by 1 + this x (what the nearest frontier "
                                            "loses there) / (median reward span); 0: all alike."),
    tau: float = typer.Option(0.05, "--tau", help="gnn: target temperature, q ∝ exp(normalised EM reward / tau)."),
    workers: Optional[str] = typer.Option(None, "--workers", metavar="K",
                                          help="gnn: rollout processes (default: cores)."),
    heldout: float = typer.Option(0.1, "--heldout", help="Fraction of maps held out for evaluation."),
    seed: int = typer.Option(0, "--seed", help="Training seed."),
) -> None:
    """Train a learned policy on a dataset; write weights and a model card (gcn: the paper's schedule
    by default; gnn: a teacher fit and DAgger rounds, resumed from <out stem>.dagger/ when run again)."""
    if model not in ("gcn", "gnn"):
        _fail(f"--model must be gcn or gnn, got {model!r}")
    if old_out is not None:
        if weights is not None:
            _fail("--out is the former name of --weights; give only --weights")
        typer.echo("note: train --out is now --weights (--out names a folder in every other command)", err=True)
        weights = old_out
    out = weights if weights is not None else Path(f"recordings/{model}/{model}.pt")
    if out.exists() and out.is_dir():
        _fail(f"--weights {out} is a folder; give a file name")
    if not (data / "dataset.json").is_file():
        _fail(f"{data} is not a dataset folder (no dataset.json)")
    if not (0 <= heldout < 1):
        _fail("--heldout must be in [0, 1)")
    if model == "gnn":
        _train_gnn(data, out, batch_graphs, epochs, lr, hidden, dagger_rounds, dagger_maps, beta, epochs_warm, workers,
                   heldout, seed, critical_weight, tau, stake_weight)
        return
    from bench.learn.training import train_from_dataset
    from explore.gcn import TrainConfig

    epochs, lr, hidden, batch_graphs = epochs or 500, lr or 1e-3, hidden or 1000, batch_graphs or 32
    if min(rounds, batch_graphs, epochs, hidden) < 1 or lr <= 0:
        _fail("--rounds, --batch-graphs, --epochs, --hidden must be >= 1, --lr > 0")
    if loss_nodes not in ("all", "frontiers"):
        _fail(f"--loss-nodes must be all or frontiers, got {loss_nodes!r}")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    tc = TrainConfig(rounds=rounds, batch_graphs=batch_graphs, epochs_per_round=epochs, lr=lr, hidden=hidden,
                     loss_nodes=loss_nodes, seed=seed)
    err = Console(stderr=True)
    columns = (TextColumn("[bold]training"), BarColumn(), MofNCompleteColumn(),
               TextColumn("loss {task.fields[loss]:.4f}"), TimeElapsedColumn())
    with Progress(*columns, console=err) as progress:
        task = progress.add_task("train", total=rounds * epochs, loss=float("nan"))

        def prog(step: int, total: int, loss: float) -> None:
            if step % 25 == 0 or step == total:
                progress.update(task, completed=step, loss=loss)

        try:
            card = train_from_dataset(data, out, tc, heldout, prog)
        except ValueError as exc:
            _fail(str(exc))
    h = card["heldout_top1_label_rate"]
    if h:
        typer.echo(f"held-out decisions {h['decisions']}: top-1 has label 1 for GCN {h['gcn']:.3f}, "
                   f"random {h['random']:.3f}, nearest {h['nearest']:.3f}")
    typer.echo(f"weights: {out} (card {out.with_suffix('.card.md')}, loss curve {out.with_suffix('.loss.png')})")


def _train_gnn(data: Path, out: Path, batch, epochs, lr, hidden, dagger_rounds: int, dagger_maps: int, beta: float,
               epochs_warm: int, workers, heldout: float, seed: int, critical_weight: float = 1.0,
               tau: float = 0.05, stake_weight: float = 10.0) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from bench.executors import available_cores
    from bench.learn.dagger import DaggerConfig, train_gnn
    from bench.parse import parse_int
    from explore.gnn import GnnTrainConfig
    from explore.weights import WeightsError

    d = GnnTrainConfig()
    tc = GnnTrainConfig(hidden=hidden or d.hidden, lr=lr or d.lr, batch_decisions=batch or d.batch_decisions,
                        epochs=epochs or d.epochs, epochs_warm=epochs_warm, tau=tau, critical_weight=critical_weight,
                        stake_weight=stake_weight, seed=seed)
    if (min(tc.hidden, tc.epochs, tc.batch_decisions, dagger_maps) < 1 or min(dagger_rounds, epochs_warm) < 0
            or tc.lr <= 0 or not (0 <= beta <= 1) or not (tau > 0) or not (critical_weight > 0)
            or not (stake_weight >= 0)):
        _fail("--hidden, --epochs, --batch-graphs, --dagger-maps must be >= 1, --dagger-rounds, --epochs-warm >= 0, "
              "--lr > 0, --beta in [0, 1], --tau and --critical-weight > 0, --stake-weight >= 0")
    n_workers = available_cores() if workers is None else parse_int(workers, "--workers", 1, 4 * available_cores())
    dc = DaggerConfig(rounds=dagger_rounds, maps_per_round=dagger_maps, beta=beta, heldout_fraction=heldout,
                      workers=n_workers)
    err = Console(stderr=True)
    columns = (TextColumn("[bold]{task.fields[stage]}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[info]}"), TimeElapsedColumn())
    with Progress(*columns, console=err) as progress:
        task = progress.add_task("train", total=1, stage="gnn", info="")

        def prog(stage: str, done: int, total: int, info: str) -> None:
            progress.update(task, completed=done, total=total, stage=stage, info=info)

        try:
            card = train_gnn(data, out, tc, dc, prog)
        except (ValueError, WeightsError) as exc:
            _fail(str(exc))
        except KeyboardInterrupt:
            import signal

            from bench.errors import Interrupted

            raise Interrupted(signal.SIGINT, "interrupted; run the same command again to resume from "
                                             f"{out.parent / (out.stem + '.dagger')}") from None
    g = card["heldout"].get("gnn")
    if g:
        for key in ("teacher_states", "own_states"):
            m = g[key]
            typer.echo(f"held-out {key.replace('_', ' ')}: {m['decisions']} decisions, top-1 label rate "
                       f"{m['top1_label_rate']:.3f}, mean regret {m['mean_regret']:.3f}, critical recall "
                       f"{m['critical_recall']:.3f}")
    typer.echo(f"weights: {out} (card {out.with_suffix('.card.md')}; "
               f"work folder {out.parent / (out.stem + '.dagger')})")


@app.command()
def report(
    run_dirs: list[Path] = typer.Argument(..., metavar="RUN_DIR...", help="Run folders (same seed and profile)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Report folder (default: <first RUN_DIR>/report)."),
    rrd: bool = typer.Option(True, "--rrd/--no-rrd", help="Also write the aggregated curves to report.rrd."),
    figure_width: float = typer.Option(7.16, "--figure-width", metavar="INCHES",
                                       help="Figure width (default: 7.16, an IEEE two-column text width)."),
    font_size: float = typer.Option(8.0, "--font-size", metavar="PT", help="Base font size of the figures."),
    reference: Optional[str] = typer.Option(None, "--reference", metavar="POLICY",
                                            help="Policy of the paired comparisons (default: em if present, else "
                                                 "the first policy)."),
) -> None:
    """Figures (paper Figs. 4-6), a summary with confidence intervals and paired tests against a reference."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from bench.report import build_report

    err = Console(stderr=True)
    columns = (TextColumn("[bold]report"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[stage]}"),
               TimeElapsedColumn())
    with Progress(*columns, console=err, transient=True) as progress:
        task = progress.add_task("report", total=None, stage="reading tables")

        def stage(name: str) -> None:
            progress.update(task, stage=name)
            progress.advance(task)

        result = build_report(run_dirs, out, rrd=rrd, progress=stage, figure_width=figure_width,
                              font_size=font_size, reference=reference)
    for note in result.notes:
        err.print(f"note: {note}", soft_wrap=True, markup=False, highlight=False)
    typer.echo(f"report folder: {result.out} ({len(result.files)} files; summary {result.out / 'summary.md'})")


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
    ports = {"--web-port": web_port, "--grpc-port": grpc_port}
    for name, port in ports.items():
        if port is not None and not viewer.port_is_free(port):
            _fail(f"{name} {port} is not a free port on {viewer.HOST}")
    if ports["--web-port"] is not None and ports["--web-port"] == ports["--grpc-port"]:
        _fail("--web-port and --grpc-port must differ")
    if screenshot is not None and (screenshot.is_dir() or screenshot.suffix.lower() != ".png"):
        _fail(f"--screenshot must name a .png file, got {screenshot}")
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
    code = viewer.open_recordings(list(sel.files), web=web, web_port=ports["--web-port"],
                                  grpc_port=ports["--grpc-port"], echo=typer.echo,
                                  note=lambda line: typer.echo(line, err=True))
    if code:
        raise typer.Exit(code)


@app.command(add_help_option=False,
             context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def timing(ctx: typer.Context) -> None:
    """Time the science core: whole trials, the split of a step, the GCN decision (timing --help)."""
    from bench.tools.timing import main as timing_main

    try:
        timing_main(list(ctx.args))
    except SystemExit as exc:  # argparse: --help or bad arguments
        raise typer.Exit(2 if exc.code not in (0, None) else 0) from None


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
    from bench.store import in_use, read_manifest

    m = read_manifest(run_dir)
    if m is None:
        _fail(f"{run_dir} is not an explore-bench run folder (no manifest.json)")
        return
    busy = in_use(run_dir)
    counts = m.counts()
    typer.echo(f"run folder: {run_dir} ({m.name}), status {m.status}"
               + (", in use by a running explore-bench process" if busy else "") + f", updated {m.updated}")
    typer.echo("trials: " + ", ".join(f"{counts.get(s, 0)} {s}" for s in ("done", "running", "failed", "pending")))
    by: dict[tuple[float, str], dict[str, int]] = {}
    for e in m.trials:
        c = by.setdefault((e.map_size, e.policy), {})
        c[e.status] = c.get(e.status, 0) + 1
    for (size, pol), c in sorted(by.items()):
        typer.echo(f"  {size:g} m {pol}: " + ", ".join(f"{c[s]} {s}" for s in ("done", "running", "failed", "pending")
                                                    if c.get(s)))
    limit = m.sessions[-1].get("trial_timeout_s") if m.sessions else None
    timed_out = sum(1 for e in m.trials if e.status == "failed" and (e.error or "").startswith("timed out after"))
    if limit is not None:
        typer.echo(f"time limit per trial: {f'{limit:g} s' if limit else 'none'}"
                   + (f" ({timed_out} trials timed out; resume runs them again)" if timed_out else ""))
    for change in m.code_changes:
        before: dict[str, Any] = change.get("from") or {}
        after: dict[str, Any] = change.get("to") or {}
        typer.echo(f"code change: policy {change.get('policy')} ({before.get('sha256')} -> {after.get('sha256')}) "
                   f"with {change.get('trials_done')} trials done, accepted with --allow-code-change "
                   f"{change.get('at', '')}")
    for e in m.trials:
        if e.status == "failed":
            typer.echo(f"failed: {e.key}: {e.error}")
    if m.status != "done" and not busy:
        typer.echo(f"resume with: {m.command}")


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
