"""The package structure: no import cycles, the science never imports the harness, and the CLI
loads the heavy libraries only in the commands that need them."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("explore", "bench")
HEAVY = ("gtsam", "numba", "torch", "pyarrow", "matplotlib", "rerun", "scipy")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            mods[".".join(parts)] = path
    return mods


def _imports(path: Path, module: str, top_level_only: bool) -> set[str]:
    """Modules of explore/bench that ``path`` imports (module level only, or everywhere);
    ``if TYPE_CHECKING:`` blocks do not count (they never run)."""
    tree = ast.parse(path.read_text(), str(path))
    found: set[str] = set()

    def visit(nodes: list[ast.stmt]) -> None:
        for node in nodes:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                continue
            if isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    pkg = module.split(".")[: -node.level] if not path.name == "__init__.py" else module.split(".")
                    base = ".".join([*pkg, base] if base else pkg)
                found.add(base)
                found.update(f"{base}.{a.name}" for a in node.names)
            if not top_level_only or isinstance(node, (ast.If, ast.Try, ast.With)):
                for child in ast.iter_child_nodes(node):
                    if isinstance(child, ast.stmt):
                        visit([child])
                if isinstance(node, ast.Try):
                    for h in node.handlers:
                        visit(h.body)

    visit(tree.body)
    return found


def _graph(top_level_only: bool) -> dict[str, set[str]]:
    mods = _modules()
    return {m: {d for d in _imports(p, m, top_level_only) if d in mods and d != m} for m, p in mods.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def test_the_walker_sees_the_known_edges():
    graph = _graph(top_level_only=True)
    assert "explore.policies" in graph["explore.registry"]
    assert "bench.shell" in graph["bench.cli"] and "bench.errors" in graph["bench.shell"]
    assert "bench.store" in graph["bench.runner"]
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]


def test_no_import_cycles_at_module_level():
    assert _cycles(_graph(top_level_only=True)) == []


def test_the_science_never_imports_the_harness():
    graph = _graph(top_level_only=False)
    bad = {m: sorted(d for d in deps if d.startswith("bench")) for m, deps in graph.items() if m.startswith("explore")}
    assert {m: d for m, d in bad.items() if d} == {}


def test_the_cli_loads_heavy_libraries_only_in_the_commands_that_need_them():
    code = ("import sys\nfrom typer.testing import CliRunner\nfrom bench.cli import app\n"
            "for args in (['--help'], ['run', '--help'], ['policies'], ['report', '--help'], ['dataset', '--help'],\n"
            "             ['train', '--help'], ['timing', '--help'], ['reference', '--help'],\n"
            "             ['reproduce', '--help']):\n"
            "    r = CliRunner().invoke(app, args)\n"
            "    assert r.exit_code == 0, (args, r.stdout, r.stderr)\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


# --- Stations (docs/design.md "Stations"): the shared floor imports no station; a station reaches
# another only through that station's declared entry modules; nothing imports the CLI.

#: The shared floor: vocabulary and plumbing every station uses.
FLOOR = frozenset({"bench", "bench.errors", "bench.files", "bench.parse", "bench.worker", "bench.tables",
                   "bench.requests", "bench.store", "bench.palette", "bench.progress", "bench.trials",
                   "bench.executors", "bench.recorder", "bench.run_request", "bench.live"})
#: station -> (the module prefix it owns, the modules other stations may import).
STATIONS = {
    "run": (("bench.runner",), frozenset({"bench.runner"})),
    "report": (("bench.report",), frozenset({"bench.report", "bench.report.build", "bench.report.load",
                                             "bench.report.stats", "bench.report.spec"})),
    "reference": (("bench.reference",), frozenset({"bench.reference"})),
    "reproduce": (("bench.reproduce",), frozenset({"bench.reproduce"})),
    "learn": (("bench.learn",), frozenset({"bench.learn.dataset", "bench.learn.training", "bench.learn.dagger"})),
    "tools": (("bench.tools",), frozenset()),
    "view": (("bench.viewer",), frozenset({"bench.viewer"})),
    "export": (("bench.export",), frozenset({"bench.export"})),
    "api": (("bench.api",), frozenset({"bench.api"})),  # the Python front door, beside the CLI
    "cli": (("bench.cli", "bench.shell"), frozenset()),  # the commands and their machinery (errors, shared options)
}


def _station(module: str) -> str | None:
    if module in FLOOR:
        return None
    for name, (prefixes, _) in STATIONS.items():
        if any(module == p or module.startswith(p + ".") for p in prefixes):
            return name
    raise AssertionError(f"{module} is neither on the shared floor nor in a station: add it to "
                         "tests/test_architecture.py FLOOR or STATIONS (and docs/design.md)")


def test_every_harness_module_has_a_place():
    for m in _modules():
        if m.startswith("bench"):
            _station(m)


def test_the_shared_floor_imports_no_station():
    graph = _graph(top_level_only=False)
    bad = {m: sorted(d for d in graph[m] if d.startswith("bench") and _station(d) is not None)
           for m in FLOOR if m in graph}
    assert {m: d for m, d in bad.items() if d} == {}


def test_stations_meet_only_through_declared_entry_points():
    graph = _graph(top_level_only=False)
    bad = []
    for m, deps in graph.items():
        if not m.startswith("bench") or (here := _station(m)) in (None, "cli"):
            continue
        for d in deps:
            there = _station(d) if d.startswith("bench") else None
            if there not in (None, here) and d not in STATIONS[there][1]:
                bad.append((m, d))
    assert sorted(bad) == []


def test_nothing_imports_the_cli():
    graph = _graph(top_level_only=False)
    assert sorted(m for m, deps in graph.items() if "bench.cli" in deps) == []


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("arch")
    done = subprocess.run([sys.executable, "-m", "bench.cli", "run", "--trials", "1", "--policies", "nearest",
                           "--map-sizes", "40", "--out", str(out), "--name", "r", "--no-record"],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return out


#: What each read-only command may load (the SLAM stack, numba and torch never).
COMMAND_LOADS = {
    "report": {"pyarrow", "matplotlib", "rerun", "scipy"},  # reads Parquet, draws, writes report.rrd
    "compare": {"pyarrow"},
    "status": {"pyarrow"},  # bench.store reads the manifest beside the tables
    "export": {"pyarrow"},
    "view": set(),  # view --help
}


def _invoke(args: list[str], block: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    """Run the CLI in a fresh interpreter; the packages of ``block`` cannot be imported there (a
    meta-path finder refuses them, as an environment without them would)."""
    code = ("import sys\n"
            "class _Block:\n"
            f"    names = {block!r}\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name.split('.')[0] in self.names:\n"
            "            raise ModuleNotFoundError(f'No module named {name!r} (blocked by the test)')\n"
            "sys.meta_path.insert(0, _Block())\n"
            "from typer.testing import CliRunner\nfrom bench.cli import app\n"
            f"r = CliRunner().invoke(app, {args!r})\n"
            "assert r.exit_code == 0, (r.stdout, r.stderr, repr(r.exception))\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))\n")
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)


@pytest.mark.slow  # whole commands in fresh interpreters (10-15 s): CI's second part
def test_read_only_commands_load_only_what_they_need(small_run, tmp_path):
    run = str(small_run / "r")
    cases = {"report": ["report", run, "--out", str(tmp_path / "rep")], "compare": ["compare", run, run],
             "status": ["status", run], "export": ["export", run, "--format", "tum", "--out", str(tmp_path / "tum")],
             "view": ["view", "--help"]}
    for name, args in cases.items():
        done = _invoke(args)
        assert done.returncode == 0, (name, done.stderr)
        loaded = set(ast.literal_eval(done.stdout.strip().splitlines()[-1]))
        assert loaded <= COMMAND_LOADS[name], (name, sorted(loaded - COMMAND_LOADS[name]))


@pytest.mark.slow  # whole commands in fresh interpreters (10-15 s): CI's second part
def test_report_runs_without_gtsam_numba_and_torch(small_run, tmp_path):
    done = _invoke(["report", str(small_run / "r"), "--out", str(tmp_path / "rep")], block=("gtsam", "numba", "torch"))
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "rep" / "summary.md").is_file() and (tmp_path / "rep" / "fig4abc_40m.png").is_file()
