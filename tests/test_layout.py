"""The package's import structure: no import cycle in kraken/ or pipelines/, and tools/ scripts
import only the package (no sibling tool, no sys.path patch). Read from the source with ast."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("kraken", "pipelines")


def _module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(module, names) of every import in the file, at any depth (lazy imports count too)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, [a.name for a in node.names]))
    return out


def _graph() -> dict[str, set[str]]:
    files = {_module_name(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for name, path in files.items():
        for module, names in _imports(path):
            if module not in files:
                continue
            # `from pkg import sub` names a submodule; anything else is the module itself.
            subs = [f"{module}.{n}" for n in names if f"{module}.{n}" in files]
            graph[name] |= set(subs) or {module}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_package_has_no_import_cycle():
    graph = _graph()
    assert "kraken.metrics.ground_truth" in graph and graph["kraken.metrics.joint"]  # the graph is read
    cycle = _cycle(graph)
    assert cycle is None, " -> ".join(cycle)


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_tools_import_only_the_package_and_the_package_imports_no_tool_or_pipeline():
    tools = {p.stem for p in (REPO / "tools").glob("*.py")}
    # bench_decode --against REV imports an old git revision's decoder from a temporary folder.
    for path in sorted((REPO / "tools").glob("*.py")):
        text = path.read_text()
        assert "sys.path" not in text or path.name == "bench_decode.py", f"{path.name} patches sys.path"
        siblings = {m.split(".")[0] for m, _ in _imports(path)} & tools
        assert not siblings, f"{path.name} imports the tools {sorted(siblings)}: what tools share belongs in kraken/"
    # `kraken preprocess` runs the Beam pipeline: that subcommand alone reaches into pipelines/.
    entry = REPO / "kraken" / "cli" / "preprocess.py"
    for path in sorted((REPO / "kraken").rglob("*.py")):
        roots = {m.split(".")[0] for m, _ in _imports(path)}
        assert "tools" not in roots and ("pipelines" not in roots or path == entry), path
