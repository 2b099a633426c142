"""The tutorial notebooks (``notebooks/``): stored without outputs, public API only, and executed top to bottom.

Each notebook asserts what it shows (tables with every range bucket, identities of the paper's equations, files that
read back); a failing assertion or any exception fails its test here. Executed headless with nbclient in a fresh
kernel whose working directory is ``notebooks/``, as Jupyter would.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import os
from pathlib import Path

import nbformat
import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
EXPECTED = ["01_inspect_frame", "02_range_and_category_breakdown", "03_false_positives", "04_range_sweep"]
#: Figures each notebook must render (PNG outputs), at least.
MIN_FIGURES = {
    "01_inspect_frame": 3,
    "02_range_and_category_breakdown": 2,
    "03_false_positives": 2,
    "04_range_sweep": 1,
}


def _code(nb: nbformat.NotebookNode) -> str:
    """The notebook's code with IPython magics commented out, as one Python module."""
    lines = []
    for cell in nb.cells:
        if cell.cell_type == "code":
            lines += [("# " + ln) if ln.lstrip().startswith(("%", "!")) else ln for ln in cell.source.splitlines()]
    return "\n".join(lines)


def test_the_four_notebooks_exist() -> None:
    assert [p.stem for p in NOTEBOOKS] == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_stored_without_outputs_and_reads_like_a_tutorial(path: Path) -> None:
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code and all(c.outputs == [] and c.execution_count is None for c in code), "clear the outputs"
    text = [c for c in nb.cells if c.cell_type == "markdown"]
    assert nb.cells[0].cell_type == "markdown" and nb.cells[0].source.startswith("# ")
    assert len(text) >= 4, "explain each stage in a markdown cell"
    prose = "\n".join(c.source for c in text)
    assert "§" in prose, "cite the paper's sections"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_uses_only_public_api(path: Path) -> None:
    tree = ast.parse(_code(nbformat.read(path, as_version=4)))
    checked = 0
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in ("detector", "workbench"):
            mod = importlib.import_module(node.module)
            for alias in node.names:
                name = alias.name
                if name.startswith("_"):
                    pytest.fail(f"{path.name}: imports private {node.module}.{name}")
                if _is_module(f"{node.module}.{name}"):
                    continue
                public = getattr(mod, "__all__", None)
                assert public is not None and name in public, f"{path.name}: {node.module}.{name} is not public API"
                checked += 1
        elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
            pytest.fail(f"{path.name}: uses private attribute {node.attr}")
    assert checked >= 3


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_runs_top_to_bottom(path: Path) -> None:
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}})
    client.execute(env={**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "module://matplotlib_inline.backend_inline"})
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    figures = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(figures) >= MIN_FIGURES[path.stem], f"{path.stem}: {len(figures)} figures rendered"
    assert all(c.execution_count is not None for c in nb.cells if c.cell_type == "code")
