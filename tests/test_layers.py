"""The package layout is the architecture: stages import only stages below them, and no module
imports itself back through others (no import circle), counting imports inside functions too.

pipeline stages, lowest first: io < config < scene < exporters < run < checks < api < cli. solvers/
sits below all of them and never imports pipeline/ (also a ruff rule).
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = ("io", "config", "scene", "exporters", "run", "checks", "api", "cli")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for top in ("solvers", "pipeline")
            for p in sorted((REPO / top).rglob("*.py"))}


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Project modules that ``name`` imports anywhere in its file (resolved to modules)."""
    is_pkg = path.name == "__init__.py"
    package = name if is_pkg else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" for a in node.names] + [mod]
        for t in targets:
            # the longest project module that is a prefix of the target
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name and not name.startswith(t + "."):
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {name: _imports(name, path, known) for name, path in mods.items()}


def _stage(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] == "solvers":
        return -1
    if len(parts) == 1:       # pipeline/__init__.py: the version string only
        return -2
    return STAGES.index(parts[1])


def test_every_pipeline_module_is_in_a_stage():
    for name in _modules():
        if name.startswith("pipeline."):
            assert name.split(".")[1] in STAGES, f"{name} belongs to no stage {STAGES}"


def test_no_import_runs_up_the_stages():
    wrong = []
    for name, deps in _graph().items():
        for dep in deps:
            if _stage(dep) > _stage(name):
                wrong.append(f"{name} imports {dep}")
    assert not wrong, "imports from a lower stage to a higher one:\n" + "\n".join(sorted(wrong))


def test_no_import_circle():
    graph = _graph()
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, trail: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                cycles.append(trail[trail.index(dep):] + [dep] if dep in trail else [node, dep])
            elif dep not in state:
                visit(dep, trail + [dep])
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not cycles, "import circles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_the_checker_sees_imports():
    # the other tests would pass trivially if the graph were empty
    graph = _graph()
    assert "solvers.integrators.base" in graph["solvers.integrators.implicit"]
    assert "pipeline.config.loader" in graph["pipeline.config"]
    assert "pipeline.api" in graph["pipeline.cli"]   # a lazy import inside a function
