"""The import structure of ``pipelines``: no module imports one that imports it back, inference does
not import training, the simulator does not import evaluation or learning, the library never imports
the CLI. Read from the source (every import statement, lazy ones inside functions included)."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "pipelines"


def import_graph() -> dict[str, set[str]]:
    """Module -> the ``pipelines`` modules (and ``pdx_cli``) it imports anywhere in its source."""
    modules = {
        ".".join(f.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__"): f
        for f in PACKAGE.rglob("*.py")
    }
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for m, f in modules.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            graph[m] |= {n for n in names if n in modules and n != m} | {n for n in names if n.startswith("pdx_cli")}
    return graph


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for nxt in graph.get(todo.pop(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def test_the_graph_sees_lazy_imports() -> None:
    graph = import_graph()
    # offline.py imports the report module inside a function only
    assert "pipelines.evaluation.report" in graph["pipelines.evaluation.offline"]
    assert "pipelines.learning.stage2" in graph["pipelines.learning.policy"]


def test_no_module_imports_one_that_imports_it_back() -> None:
    graph = import_graph()
    cycles = sorted(m for m in graph if m in reachable(graph, m))
    assert not cycles, f"modules on an import cycle: {cycles}"


def test_inference_does_not_import_training() -> None:
    graph = import_graph()
    training = {"pipelines.learning.train_stage1", "pipelines.learning.train_stage2", "pipelines.learning.training"}
    for inference in (
        "pipelines.learning.policy",
        "pipelines.learning.model_io",
        "pipelines.evaluation.controller",
        "pipelines.evaluation.offline",
        "pipelines.evaluation.closed_loop",
    ):
        assert not reachable(graph, inference) & training, inference


def test_layers() -> None:
    graph = import_graph()
    for m in graph:
        reach = reachable(graph, m)
        assert not any(r.startswith("pdx_cli") for r in reach), f"{m} imports the CLI"
        if m.startswith("pipelines.sim"):
            assert not any(r.startswith(("pipelines.evaluation", "pipelines.learning")) for r in reach), m
