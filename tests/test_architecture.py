"""The package structure: no import cycles, the science never imports the harness, and the CLI
loads the heavy libraries only in the commands that need them."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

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
    assert "bench.errors" in graph["bench.cli"]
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
            "for args in (['--help'], ['run', '--help'], ['policies'], ['report', '--help']):\n"
            "    r = CliRunner().invoke(app, args)\n"
            "    assert r.exit_code == 0, (args, r.stdout, r.stderr)\n"
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
