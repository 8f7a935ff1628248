"""The ``explore-bench`` command line: a thin shell over bench.runner and bench.store.

Exit codes: 0 everything done; 1 some trial failed (the others ran; see the manifest); 2 bad input
(one line on stderr, nothing written in an existing run folder); 130 interrupted (resume with the
same command and ``--name``).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from bench.runner import UsageError, execute, plan_run, policy_summary, start_executor
from bench.trials import TrialResult, TrialSpec

app = typer.Typer(name="explore-bench", add_completion=False, no_args_is_help=True,
                  pretty_exceptions_enable=False,
                  help="Benchmark robot exploration policies under SLAM uncertainty (Chen et al., ISRR 2019).")


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"explore-bench: error: {message}", err=True)
    raise typer.Exit(code)


@app.callback()
def main() -> None:
    """Benchmark robot exploration policies under SLAM uncertainty (Chen et al., ISRR 2019)."""


@app.command()
def run(
    trials: str = typer.Option("2", "--trials", metavar="N", help="Trials (seeded worlds) per map size, N >= 1."),
    policies: Optional[str] = typer.Option(None, "--policies", metavar="P1,P2",
                                           help="Comma-separated policies (default: every registered policy)."),
    map_sizes: str = typer.Option("40", "--map-sizes", metavar="L1,L2", help="Comma-separated map sides, metres."),
    profile: str = typer.Option("paper", "--profile", help="Constants profile: paper or lab."),
    seed: str = typer.Option("0", "--seed", metavar="S", help="Root seed (>= 0) of the whole run."),
    out: Path = typer.Option(Path("recordings"), "--out", help="Folder that holds run folders."),
    name: Optional[str] = typer.Option(None, "--name", help="Run folder name (default: run-<timestamp>). "
                                       "An existing folder of the same request is resumed."),
    workers: Optional[str] = typer.Option(None, "--workers", metavar="K",
                                          help="Worker processes (default: number of cores; with ray, every CPU "
                                          "of the cluster)."),
    executor: str = typer.Option("local", "--executor",
                                 help="local (process pool), serial (this process) or ray (needs the ray extra)."),
    address: Optional[str] = typer.Option(None, "--address", metavar="auto|HOST:PORT",
                                          help="Ray cluster for --executor ray (default: start a local Ray)."),
    record: bool = typer.Option(True, "--record/--no-record", help="Write a Rerun .rrd per trial and policy."),
    em_mode: Optional[str] = typer.Option(None, "--em-mode",
                                          help="EM forward simulation: belief or oracle (default: the profile's)."),
    weights: Optional[Path] = typer.Option(None, "--weights", metavar="PATH",
                                           help="GCN weights (default: the ones shipped for the profile)."),
) -> None:
    """Run every policy on the same seeded trials; write recordings, tables and a manifest."""
    try:
        plan = plan_run(trials=trials, policies=policies, map_sizes=map_sizes, profile=profile, seed=seed,
                        out=out, name=name, workers=workers, executor=executor, record=record,
                        em_mode=em_mode, weights=weights, address=address)
        # a local Ray, or the connection to the cluster at --address, before anything is written
        pool = start_executor(plan, on_start=lambda what: typer.echo(what, err=True))
    except UsageError as exc:
        _fail(str(exc))
    err = Console(stderr=True)
    for note in plan.notes:
        err.print(note, soft_wrap=True, markup=False, highlight=False)
    columns = (TextColumn("[bold]trials"), BarColumn(), MofNCompleteColumn(),
               TextColumn("done · running {task.fields[running]} · failed {task.fields[failed]}"),
               TimeElapsedColumn())
    state = {"running": 0, "failed": 0}
    with Progress(*columns, console=err, transient=False) as progress:
        task = progress.add_task("trials", total=None, running=0, failed=0)

        def on_plan(total: int, already: int) -> None:
            progress.update(task, total=total, completed=already)
            if already:
                err.print(f"resuming {plan.path}: {already} of {total} trials already done", soft_wrap=True,
                          markup=False, highlight=False)

        def on_event(kind: str, spec: TrialSpec, result: TrialResult | None) -> None:
            if kind == "start":
                state["running"] += 1
            else:
                state["running"] -= 1
                if result is not None and result.status != "done":
                    state["failed"] += 1
                progress.advance(task)
            progress.update(task, **state)

        try:
            outcome = execute(plan, on_event=on_event, on_plan=on_plan, executor=pool)
        except UsageError as exc:
            _fail(str(exc))
        except KeyboardInterrupt:
            err.print(f"interrupted; resume with: {plan.command()}", soft_wrap=True, markup=False, highlight=False)
            raise typer.Exit(130)
    _print_summary(plan.path)
    for r in outcome.failed:
        typer.echo(f"failed: {r.spec.label}: {r.error}", err=True)
    typer.echo(f"run folder: {plan.path}")
    if outcome.failed:
        raise typer.Exit(1)


def _fmt(v: float, digits: int = 3) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}g}"


def _print_summary(run_dir: Path) -> None:
    table = Table(title="Per policy (means over finished trials; final values at the end of each trial)")
    for col in ("policy", "trials", "steps", "distance m", "explored", "lm error m", "lm unc", "max pose unc",
                "decision ms"):
        table.add_column(col, justify="left" if col == "policy" else "right")
    for r in policy_summary(run_dir):
        table.add_row(r["policy"], f"{r['done']}/{r['total']}", _fmt(r["steps"], 4), _fmt(r["distance"], 4),
                      _fmt(r["explored"]), _fmt(r["landmark_error"]), _fmt(r["landmark_uncertainty"]),
                      _fmt(r["max_pose_uncertainty"]), _fmt(r["decision_ms"]))
    Console(width=max(110, Console().width)).print(table)


@app.command()
def compare(run_a: Path = typer.Argument(..., help="A run folder."),
            run_b: Path = typer.Argument(..., help="Another run folder.")) -> None:
    """Check that two runs have identical tables (every column except wall-clock times)."""
    from bench.store import WALL_CLOCK_COLUMNS, compare_runs

    for p in (run_a, run_b):
        if not all((p / f"{t}.parquet").exists() for t in ("steps", "decisions", "trials")):
            _fail(f"{p} holds no finished run tables")
    diffs = compare_runs(run_a, run_b)
    if diffs:
        for d in diffs:
            typer.echo(d)
        raise typer.Exit(1)
    typer.echo(f"identical tables (wall-clock columns {', '.join(sorted(WALL_CLOCK_COLUMNS))} not compared)")


@app.command()
def dataset(
    out: Path = typer.Argument(Path("recordings/datasets/paper40"), help="Dataset folder (created; resumed)."),
    maps: str = typer.Option("500", "--maps", metavar="N", help="Training maps (EM-teacher trials), N >= 1."),
    map_size: float = typer.Option(40.0, "--map-size", help="Map side, metres."),
    profile: str = typer.Option("paper", "--profile", help="Constants profile: paper or lab."),
    seed: str = typer.Option("0", "--seed", help="Root seed of the training domain (never an evaluation seed)."),
    workers: Optional[str] = typer.Option(None, "--workers", metavar="K", help="Worker processes (default: cores)."),
) -> None:
    """Run the EM teacher on training maps and store graphs, rewards and labels for the GCN."""
    from bench.dataset import DatasetSpec, generate
    from bench.executors import available_cores
    from bench.runner import _int
    from explore.config import PROFILES, make_config

    try:
        n_maps = _int(maps, "--maps", 1)
        root = _int(seed, "--seed", 0)
        n_workers = available_cores() if workers is None else _int(workers, "--workers", 1)
    except UsageError as exc:
        _fail(str(exc))
    if profile not in PROFILES:
        _fail(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    try:
        make_config(profile, map_size)
    except ValueError as exc:
        _fail(f"invalid configuration: {exc}")
    err = Console(stderr=True)
    columns = (TextColumn("[bold]maps"), BarColumn(), MofNCompleteColumn(),
               TextColumn("decisions {task.fields[decisions]}"), TimeElapsedColumn())
    with Progress(*columns, console=err) as progress:
        task = progress.add_task("maps", total=n_maps, decisions=0)

        def prog(done: int, total: int, decisions: int) -> None:
            progress.update(task, completed=done, decisions=decisions)

        try:
            summary = generate(out, n_maps, DatasetSpec(profile, map_size, root), n_workers, prog)
        except ValueError as exc:
            _fail(str(exc))
        except OSError as exc:
            _fail(f"cannot write {out}: {exc.strerror or exc}")
    typer.echo(f"dataset folder: {out} ({summary['generated']} maps generated now, "
               f"{summary['decisions_generated']} decisions)")


@app.command()
def train(
    data: Path = typer.Argument(..., help="A dataset folder made by `explore-bench dataset`."),
    model: str = typer.Option("gcn", "--model", help="gcn (the paper's GCN) or gnn (message passing + DAgger)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Weight file to write (default recordings/<model>/<model>.pt)."),
    rounds: int = typer.Option(20, "--rounds", help="gcn: rounds, a new random batch of graphs each."),
    batch_graphs: Optional[int] = typer.Option(None, "--batch-graphs", help="Graphs (decisions) per batch (gcn 32, gnn 64)."),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="gcn: steps per batch (500); gnn: epochs of the first fit (8)."),
    lr: Optional[float] = typer.Option(None, "--lr", help="Adam learning rate (gcn 1e-3, gnn 2e-3)."),
    hidden: Optional[int] = typer.Option(None, "--hidden", help="Hidden units (gcn 1000, gnn 32)."),
    loss_nodes: str = typer.Option("all", "--loss-nodes", help="gcn: all (labels of poses/landmarks are 0) or frontiers."),
    dagger_rounds: int = typer.Option(3, "--dagger-rounds", help="gnn: DAgger rounds after the teacher fit."),
    dagger_maps: int = typer.Option(100, "--dagger-maps", help="gnn: fresh training maps rolled out per round."),
    beta: float = typer.Option(0.5, "--beta", help="gnn: teacher-control probability of round 1 (falls to 0)."),
    epochs_warm: int = typer.Option(3, "--epochs-warm", help="gnn: epochs on all data after each round."),
    critical_weight: float = typer.Option(1.0, "--critical-weight", help="gnn: loss weight of a decision in which EM rejects the nearest frontier."),
    tau: float = typer.Option(0.05, "--tau", help="gnn: target temperature, q ∝ exp(normalised EM reward / tau)."),
    workers: Optional[str] = typer.Option(None, "--workers", metavar="K", help="gnn: rollout processes (default: cores)."),
    heldout: float = typer.Option(0.1, "--heldout", help="Fraction of maps held out for evaluation."),
    seed: int = typer.Option(0, "--seed", help="Training seed."),
) -> None:
    """Train a learned policy on a dataset; write weights and a model card (gcn: the paper's schedule
    by default; gnn: a teacher fit and DAgger rounds, resumed from <out stem>.dagger/ when run again)."""
    if model not in ("gcn", "gnn"):
        _fail(f"--model must be gcn or gnn, got {model!r}")
    out = out if out is not None else Path(f"recordings/{model}/{model}.pt")
    if out.exists() and out.is_dir():
        _fail(f"--out {out} is a folder; give a file name")
    if not (data / "dataset.json").is_file():
        _fail(f"{data} is not a dataset folder (no dataset.json)")
    if not (0 <= heldout < 1):
        _fail("--heldout must be in [0, 1)")
    if model == "gnn":
        _train_gnn(data, out, batch_graphs, epochs, lr, hidden, dagger_rounds, dagger_maps, beta, epochs_warm, workers, heldout,
                   seed, critical_weight, tau)
        return
    from bench.training import train_from_dataset
    from explore.gcn import TrainConfig

    epochs, lr, hidden, batch_graphs = epochs or 500, lr or 1e-3, hidden or 1000, batch_graphs or 32
    if min(rounds, batch_graphs, epochs, hidden) < 1 or lr <= 0:
        _fail("--rounds, --batch-graphs, --epochs, --hidden must be >= 1, --lr > 0")
    if loss_nodes not in ("all", "frontiers"):
        _fail(f"--loss-nodes must be all or frontiers, got {loss_nodes!r}")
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
               tau: float = 0.05) -> None:
    from bench.dagger import DaggerConfig, train_gnn
    from bench.executors import available_cores
    from bench.runner import _int
    from explore.gcn import WeightsError
    from explore.gnn import GnnTrainConfig

    d = GnnTrainConfig()
    tc = GnnTrainConfig(hidden=hidden or d.hidden, lr=lr or d.lr, batch_decisions=batch or d.batch_decisions,
                        epochs=epochs or d.epochs, epochs_warm=epochs_warm, tau=tau, critical_weight=critical_weight,
                        seed=seed)
    if min(tc.hidden, tc.epochs, tc.batch_decisions, dagger_maps) < 1 or min(dagger_rounds, epochs_warm) < 0 or tc.lr <= 0 \
            or not (0 <= beta <= 1) or not (tau > 0) or not (critical_weight > 0):
        _fail("--hidden, --epochs, --batch-graphs, --dagger-maps must be >= 1, --dagger-rounds, --epochs-warm >= 0, --lr > 0, "
              "--beta in [0, 1], --tau and --critical-weight > 0")
    try:
        n_workers = available_cores() if workers is None else _int(workers, "--workers", 1)
    except UsageError as exc:
        _fail(str(exc))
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
            typer.echo(f"explore-bench: interrupted; run the same command again to resume from "
                       f"{out.parent / (out.stem + '.dagger')}", err=True)
            raise typer.Exit(130)
    g = card["heldout"].get("gnn")
    if g:
        for key in ("teacher_states", "own_states"):
            m = g[key]
            typer.echo(f"held-out {key.replace('_', ' ')}: {m['decisions']} decisions, top-1 label rate "
                       f"{m['top1_label_rate']:.3f}, mean regret {m['mean_regret']:.3f}, critical recall "
                       f"{m['critical_recall']:.3f}")
    typer.echo(f"weights: {out} (card {out.with_suffix('.card.md')}; work folder {out.parent / (out.stem + '.dagger')})")


@app.command()
def report(
    run_dirs: list[Path] = typer.Argument(..., metavar="RUN_DIR...", help="Run folders (same seed and profile)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Report folder (default: <first RUN_DIR>/report)."),
    rrd: bool = typer.Option(True, "--rrd/--no-rrd", help="Also write the aggregated curves to report.rrd."),
) -> None:
    """Figures (paper Figs. 4-6), a summary with confidence intervals and paired tests against EM."""
    from bench.report import ReportError, build_report

    err = Console(stderr=True)
    columns = (TextColumn("[bold]report"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[stage]}"),
               TimeElapsedColumn())
    try:
        with Progress(*columns, console=err, transient=True) as progress:
            task = progress.add_task("report", total=None, stage="reading tables")

            def stage(name: str) -> None:
                progress.update(task, stage=name)
                progress.advance(task)

            result = build_report(run_dirs, out, rrd=rrd, progress=stage)
    except ReportError as exc:
        _fail(str(exc))
    for note in result.notes:
        err.print(f"note: {note}", soft_wrap=True, markup=False, highlight=False)
    typer.echo(f"report folder: {result.out} ({len(result.files)} files; summary {result.out / 'summary.md'})")


@app.command()
def view(
    run_dir: Path = typer.Argument(..., metavar="RUN_DIR", help="A run folder (made by `explore-bench run`)."),
    map_size: Optional[str] = typer.Option(None, "--map-size", metavar="M",
                                           help="Map side, metres (default: the run's smallest)."),
    trial: Optional[str] = typer.Option(None, "--trial", metavar="K", help="Trial index (default: the lowest)."),
    policy: Optional[list[str]] = typer.Option(None, "--policy", metavar="P",
                                               help="A policy to open (repeat, or comma-separate) "
                                                    "(default: every policy of the trial)."),
    web: bool = typer.Option(False, "--web", help="Serve the web viewer even where a native one could start."),
    web_port: Optional[str] = typer.Option(None, "--web-port", metavar="P",
                                           help="Web viewer page port (default: 9090 if free, else any)."),
    grpc_port: Optional[str] = typer.Option(None, "--grpc-port", metavar="Q",
                                            help="Port the recordings are served on (default: 9876 if free, else any)."),
    screenshot: Optional[Path] = typer.Option(None, "--screenshot", metavar="PNG",
                                              help="Instead: serve, screenshot the viewer in headless "
                                                   "Chromium (see .ci/install-viewer), write PNG, stop."),
) -> None:
    """Open one trial's recordings in the Rerun viewer (native, or the web viewer on 127.0.0.1)."""
    from bench import viewer
    from bench.runner import _int

    try:
        sel = viewer.select(run_dir, map_size, trial, policy)
        ports = {name: None if value is None else _int(value, name, 1) for name, value in
                 (("--web-port", web_port), ("--grpc-port", grpc_port))}
    except UsageError as exc:
        _fail(str(exc))
    for name, port in ports.items():
        if port is not None and (port > 65535 or not viewer.port_is_free(port)):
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
        except UsageError as exc:
            _fail(str(exc))
        except RuntimeError as exc:
            typer.echo(f"explore-bench: {exc}", err=True)
            raise typer.Exit(1)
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
    from bench.timing import main as timing_main

    try:
        timing_main(list(ctx.args))
    except SystemExit as exc:  # argparse: --help or bad arguments
        raise typer.Exit(2 if exc.code not in (0, None) else 0)


@app.command("policies")
def list_policies() -> None:
    """List the registered policies."""
    from explore.registry import policy_names

    for p in policy_names():
        typer.echo(p)


if __name__ == "__main__":  # python -m bench.cli
    sys.exit(app())
