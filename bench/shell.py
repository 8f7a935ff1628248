"""The machinery of the ``explore-bench`` command line (``bench.cli`` holds the commands).

``BenchGroup``: every ``bench.errors.BenchError`` a command raises, and every usage error of the
command line itself (an unknown option, a missing argument), becomes one line
``explore-bench: error: ...`` on stderr and its exit code, caught once, here. The choice types
(``Profile``, ``ExecutorName``, ``EMMode``) and the options that several commands take, declared
once as ``Annotated`` aliases (``ProfileOpt``, ``WorkersOpt``, ``ExecutorOpt``, ``AddressOpt``,
``IntervalOpt``, ``JsonOpt``); each command gives its own default, its request's. Light: typer and
the light request modules only.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from enum import StrEnum
from typing import Annotated, Any, NoReturn, Optional

import typer
from typer import Option, echo
from typer.core import TyperGroup

from bench.errors import BenchError
from bench.requests import ExecutorRequest
from bench.worker import quiet_native_logs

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
            code = report_error("aborted", 130)
        except typer.TyperException as exc:  # usage errors of the command line itself (typer's click)
            if type(exc).__name__ == "NoArgsIsHelpError":  # the help was printed: a usage error all the same
                if standalone_mode:
                    sys.exit(2)
                return 2
            ctx = getattr(exc, "ctx", None)
            hint = f" (see {ctx.command_path} --help)" if ctx is not None else ""
            message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
            code = report_error(message + hint, int(getattr(exc, "exit_code", 2)))
        except BenchError as exc:
            code = report_error(str(exc), exc.exit_code)
        else:
            code = rv if isinstance(rv, int) else 0
        if standalone_mode:
            sys.exit(code)
        return code


def make_app() -> typer.Typer:
    """The ``explore-bench`` app: its group (``BenchGroup``), ``--version``, ``-h``; every command but
    ``view`` quiets rerun's native logs (``bench.worker.quiet_native_logs``)."""
    app = typer.Typer(name=PROG, cls=BenchGroup, add_completion=True, no_args_is_help=True,
                      pretty_exceptions_enable=False,
                      help="Benchmark robot exploration policies under SLAM uncertainty (Chen et al., ISRR 2019).")

    @app.callback(context_settings={"help_option_names": ["-h", "--help"]})
    def main(ctx: typer.Context, version: bool = Option(False, "--version", callback=print_version, is_eager=True,
                                                        help="Print the version and exit.")) -> None:
        """Benchmark robot exploration policies under SLAM uncertainty (Chen et al., ISRR 2019)."""
        if ctx.invoked_subcommand != "view":  # the viewer's own messages stay
            quiet_native_logs()

    return app


def report_error(message: str, code: int) -> int:
    echo(f"{PROG}: error: {' '.join(message.split())}", err=True)
    return code


def fail(message: str, code: int = 2) -> NoReturn:
    raise BenchError(message, code)


def print_version(value: bool) -> None:
    """The ``--version`` callback."""
    if value:
        from bench.files import project_version

        echo(f"{PROG} {project_version()}")
        raise typer.Exit(0)


def load_plugins() -> None:
    """``bench.worker.load_plugins``, a plugin that cannot be loaded being bad input (exit 2)."""
    from bench.worker import PluginError
    from bench.worker import load_plugins as load

    try:
        load()
    except PluginError as exc:
        fail(f"cannot load a plugin: {exc}")


def given(ctx: typer.Context, name: str) -> bool:
    """Whether the command line gave parameter ``name`` (not its default)."""
    return getattr(ctx.get_parameter_source(name), "name", None) == "COMMANDLINE"


def executor(executor: ExecutorName | None, workers: int | None, address: str | None) -> ExecutorRequest:
    return ExecutorRequest(executor.value if executor is not None else None, workers, address)


ProfileOpt = Annotated[Profile, Option("--profile", help="Constants profile (explore/config.py).")]
WorkersOpt = Annotated[Optional[int], Option("--workers", metavar="K", min=1, help="Worker processes (default: the "
                                             "cores here; with ray, every CPU of the cluster).")]
RolloutWorkersOpt = Annotated[Optional[int], Option("--workers", metavar="K", min=1, help="gnn: rollout processes "
                                                    "(default: the cores here).")]
ExecutorOpt = Annotated[Optional[ExecutorName], Option("--executor", help="local (process pool), serial (this "
                                                       "process) or ray (the ray extra); unset: serial for one "
                                                       "worker, else local.")]
AddressOpt = Annotated[Optional[str], Option("--address", metavar="auto|HOST:PORT", help="Ray cluster for --executor "
                                             "ray (default: start a local Ray).")]
IntervalOpt = Annotated[float, Option("--progress-interval", metavar="SECONDS", min=1.0,
                                      help="Without a terminal: print a progress line this often.")]
JsonOpt = Annotated[bool, Option("--json", help="Print the result (summary, comparison) as JSON on stdout.")]
