"""The floor plan of ``src/closecap``, checked on its import graph (every import, at any depth).

Layers, bottom to top (docs/ARCHITECTURE.md, "Layers"):

- base: ``types``, ``errors``, ``keypoints``, ``runtime``, ``cameras``, ``body``, ``io``;
- ``mocap`` (motion-capture clips and retargeting onto the body model);
- stages: ``calib``, ``detect``, ``track``, ``fit``, ``export``; never one another;
- ``viz`` and ``eval``, which use stages; ``pipeline``, which orchestrates stages, pictures and
  the report's quality measures;
- ``commands``, ``cli``, ``__main__`` on top.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "closecap"

BASE = {
    "types",
    "errors",
    "keypoints",
    "runtime",
    "safe_pickle",
    "cameras",
    "body",
    "io",
    "__init__",
}
STAGES = {"calib", "detect", "track", "fit", "export"}
ALLOWED: dict[str, set[str]] = {
    **{name: BASE for name in BASE},
    "mocap": BASE,
    **{stage: BASE for stage in STAGES},
    "viz": BASE | STAGES,
    "eval": BASE | STAGES | {"mocap", "viz"},
    "pipeline": BASE | STAGES | {"viz", "eval"},
}
TOP = {"commands", "cli", "__main__"}
# Third-party modules that may be imported inside a function: optional extras (the reason is
# written at each such import) and heavy modules only one command path needs.
OPTIONAL = {
    "onnx",
    "onnxruntime",
    "ultralytics",
    "torch",
    "moderngl",
    "imageio_ffmpeg",
    "ray",
    "rerun",
    "c3d",
    "ai_edge_litert",
    "atheris",
}


def _imports(path: Path) -> list[tuple[str, ast.stmt, bool]]:
    """(module imported, node, whether inside a function) for every absolute import."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found: list[tuple[str, ast.stmt, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue  # annotations only: no import at run time
            inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                found.extend((a.name, child, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.level == 0 and child.module:
                found.append((child.module, child, in_function))
            visit(child, inner)

    visit(tree, False)
    return found


def _package(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    return rel.parts[0]


def _modules() -> list[Path]:
    return sorted(SRC.rglob("*.py"))


def test_every_package_has_a_layer():
    names = {_package(p) for p in _modules()}
    assert names <= set(ALLOWED) | TOP, sorted(names - set(ALLOWED) - TOP)


def test_no_import_from_a_lower_layer_to_a_higher_one():
    wrong = []
    for path in _modules():
        here = _package(path)
        if here in TOP:
            continue
        for module, node, _ in _imports(path):
            parts = module.split(".")
            if parts[0] != "closecap" or len(parts) < 2 or parts[1] == here:
                continue
            if parts[1] not in ALLOWED[here]:
                wrong.append(f"{path.relative_to(SRC)}:{node.lineno} imports {module}")
    assert not wrong, "\n".join(wrong)


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    parts = ("closecap", *rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_no_import_cycle_between_modules():
    """No two modules import each other, directly or through others (package ``__init__``
    re-exports excepted: a package's own modules may import siblings it re-exports)."""
    graph: dict[str, set[str]] = {}
    names = {_module_name(p): p for p in _modules()}
    for name, path in names.items():
        deps = set()
        for module, _, _ in _imports(path):
            if module in names and module != name:
                deps.add(module)
        graph[name] = deps
    # ``__init__`` modules only re-export: drop edges into packages (a from-import of a package
    # resolves to its submodules, which are in the graph themselves).
    packages = {n for n, p in names.items() if p.name == "__init__.py"}
    graph = {n: {d for d in deps if d not in packages} for n, deps in graph.items()}
    cycles = []
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph[n]):
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d) :] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
    assert not cycles, "\n".join(cycles)


def test_imports_at_module_top_except_optional_extras():
    lazy = []
    for path in _modules():
        for module, node, in_function in _imports(path):
            if in_function and module.split(".")[0] not in OPTIONAL:
                lazy.append(f"{path.relative_to(SRC)}:{node.lineno} imports {module}")
    assert not lazy, "\n".join(lazy)
