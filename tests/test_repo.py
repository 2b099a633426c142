"""Repository contracts: the README quick start, what CI runs, and the direction of imports (ARCHITECTURE.md §6)."""

from __future__ import annotations

import ast
import re
import subprocess
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def quick_start_lines() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text.split("## Quick start", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "README quick start must hold a fenced bash block"
    return [ln for ln in block.group(1).splitlines()]


def test_quick_start_is_exactly_two_commands() -> None:
    lines = quick_start_lines()
    assert len(lines) == 2 and all(ln.strip() for ln in lines)
    assert "demo" in lines[0] and "test" in lines[1]


def test_ci_runs_exactly_the_readme_test_command() -> None:
    ci = [ln.strip() for ln in (REPO / ".ci" / "run").read_text().splitlines()]
    commands = [ln for ln in ci if ln and not ln.startswith("#") and not ln.startswith(("set ", "cd "))]
    assert commands == [quick_start_lines()[1]]


def test_test_script_treats_no_tests_as_failure() -> None:
    text = (REPO / "scripts" / "test.sh").read_text()
    assert '"$rc" -eq 5' in text and "exit 1" in text


def test_detector_imports_only_torch_and_numpy() -> None:
    code = (
        "import sys, detector, detector.boxes, detector.data.io, detector.data.kitti, detector.data.info;"
        "bad = sorted(m for m in ('open3d', 'rerun', 'viser', 'pandas', 'matplotlib', 'shapely') if m in sys.modules);"
        "print(','.join(bad))"
    )
    out = subprocess.run([str(REPO / ".venv" / "bin" / "python"), "-c", code], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == ""


# ----------------------------------------------------------------------------------------------------------------------
# layering (ARCHITECTURE.md §6): imports point one way
# ----------------------------------------------------------------------------------------------------------------------


def _is_type_checking(test: ast.expr) -> bool:
    """``if TYPE_CHECKING:`` or ``if typing.TYPE_CHECKING:``."""
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.Module) -> list[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement of a module, also inside functions and classes, with whether it runs at runtime."""
    found: list[tuple[ast.Import | ast.ImportFrom, bool]] = []

    def visit(node: ast.AST, runtime: bool) -> None:
        if isinstance(node, ast.Import | ast.ImportFrom):
            found.append((node, runtime))
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                visit(child, False)
            for child in node.orelse:
                visit(child, runtime)
            return
        for child in ast.iter_child_nodes(node):
            visit(child, runtime)

    visit(tree, True)
    return found


def import_graph(root: Path, packages: Sequence[str]) -> dict[str, list[tuple[str, int, bool]]]:
    """Module → its imports ``(imported module, line, runtime)`` for the ``.py`` files of ``packages`` under ``root``.

    ``import a.b.c`` and ``from a.b import c`` (where ``a.b.c`` is a module) point to ``a.b.c`` itself, not to the
    ``__init__`` of the packages above it; ``from a.b import name`` points to ``a.b``; relative imports are resolved.
    Imported names outside ``packages`` are kept as written (so ``workbench`` seen from a tree without it still counts).
    """
    files = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph: dict[str, list[tuple[str, int, bool]]] = {}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        edges = []
        for node, runtime in _imports(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join([*anchor, base] if base else anchor)
                subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in files]
                targets = subs if len(subs) == len(node.names) else [*subs, base]
            edges += [(t, node.lineno, runtime) for t in targets]
        graph[module] = edges
    return graph


def _cycles(graph: dict[str, list[tuple[str, int, bool]]]) -> list[list[str]]:
    """Strongly connected components of more than one module over the runtime imports (Tarjan)."""
    succ = {m: sorted({t for t, _, rt in e if rt and t in graph and t != m}) for m, e in graph.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def strongconnect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in succ[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(succ):
        if v not in index:
            strongconnect(v)
    return sorted(out)


def layering_violations(root: Path, packages: Sequence[str] = ("detector", "workbench")) -> list[str]:
    """The breaches of ARCHITECTURE.md §6 in the tree at ``root``, one line each:

    * a ``detector`` module importing ``workbench`` (any import, also under ``TYPE_CHECKING``);
    * a ``detector`` module outside ``detector.train`` importing ``detector.train``;
    * an import cycle (runtime imports only) among the modules of ``packages``.
    """

    def under(name: str, pkg: str) -> bool:
        return name == pkg or name.startswith(pkg + ".")

    graph = import_graph(root, packages)
    found = []
    for module, edges in sorted(graph.items()):
        if not under(module, "detector"):
            continue
        for target, line, _ in edges:
            if under(target, "workbench"):
                found.append(f"{module}:{line} imports {target}: detector never imports the workbench")
            if under(target, "detector.train") and not under(module, "detector.train"):
                found.append(f"{module}:{line} imports {target}: only detector.train itself imports detector.train")
    found += [f"import cycle: {' <-> '.join(c)}" for c in _cycles(graph)]
    return found


def test_layering_checker_reports_each_violation(tmp_path: Path) -> None:
    files = {
        "detector/__init__.py": "",
        "detector/boxes.py": "import numpy\n",
        # detector -> workbench, hidden in a function body
        "detector/viz.py": "def show():\n    from workbench.evaluate import main\n",
        # a stage reaching into training
        "detector/model.py": "from detector.train.losses import rpn_loss\n",
        "detector/train/__init__.py": "",
        "detector/train/losses.py": "from detector import boxes\n",
        "detector/train/loop.py": "from detector.train import losses\nfrom . import losses as again\n",
        # a cycle through a function-body import and a relative import: a -> b -> c -> a
        "detector/a.py": "from detector import b\n",
        "detector/b.py": "def f():\n    from .c import g\n",
        "detector/c.py": "import detector.a\ndef g(): ...\n",
        # TYPE_CHECKING imports are not a cycle: d -> e (runtime), e -> d (typing only)
        "detector/d.py": "import detector.e\n",
        "detector/e.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from detector.d import X\n",
        "workbench/__init__.py": "",
        "workbench/evaluate.py": "import detector.a\n\ndef main(): ...\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    assert layering_violations(tmp_path) == [
        "detector.model:1 imports detector.train.losses: only detector.train itself imports detector.train",
        "detector.viz:2 imports workbench.evaluate: detector never imports the workbench",
        "import cycle: detector.a <-> detector.b <-> detector.c",
    ]
    (tmp_path / "detector/c.py").write_text("def g(): ...\n")
    (tmp_path / "detector/model.py").write_text("from detector.boxes import numpy\n")
    (tmp_path / "detector/viz.py").write_text("def show(): ...\n")
    assert layering_violations(tmp_path) == []


def test_imports_point_one_way() -> None:
    assert layering_violations(REPO) == []
