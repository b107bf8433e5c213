"""Every committed notebook is a clean, executed, self-checking document.

Checks, for each ``notebooks/*.ipynb``: valid nbformat; kernelspec ``python3``; executed top to
bottom (every non-empty code cell has outputs or an execution count, counts are 1..n in order, no
error outputs); no ``import *``; the first code cell imports from ``vdepth`` and calls ``vdepth.notebook.setup()`` (or sets the CI switch);
the last cell is a code cell of ``assert`` statements; the file is under a size cap and no single
output image is larger than ~300 KB. Execution itself is checked by nbval (``make notebooks``).
"""
from __future__ import annotations

import ast
import base64
import json
import os
from pathlib import Path

import pytest

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
MAX_NOTEBOOK_BYTES = 2_000_000
MAX_IMAGE_BYTES = 300_000
IMAGE_MIMES = ("image/png", "image/jpeg", "image/gif", "image/webp")


def load(path: Path) -> dict:
    with path.open(encoding="utf-8") as fh:
        return json.load(fh)


def code_cells(nb: dict) -> list[dict]:
    return [c for c in nb["cells"] if c["cell_type"] == "code"]


def source(cell: dict) -> str:
    src = cell.get("source", "")
    return "".join(src) if isinstance(src, list) else src


def python_ast(cell: dict, path: Path) -> ast.Module:
    """Parse a code cell, blanking IPython magics and shell escapes (lines starting % or !)."""
    lines = ["" if line.lstrip().startswith(("%", "!")) else line for line in source(cell).splitlines()]
    try:
        return ast.parse("\n".join(lines))
    except SyntaxError as err:
        pytest.fail(f"{path.name}: a code cell does not parse: {err}")


def test_notebooks_exist():
    assert NOTEBOOKS, f"no notebooks under {NOTEBOOK_DIR}"


@pytest.fixture(params=NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def notebook(request) -> tuple[Path, dict]:
    return request.param, load(request.param)


def test_format_and_kernelspec(notebook):
    path, nb = notebook
    assert nb.get("nbformat") == 4, f"{path.name}: nbformat {nb.get('nbformat')}, expected 4"
    name = nb.get("metadata", {}).get("kernelspec", {}).get("name")
    assert name == "python3", f"{path.name}: kernelspec name {name!r}, expected 'python3'"


def test_executed_in_order(notebook):
    path, nb = notebook
    cells = [c for c in code_cells(nb) if source(c).strip()]
    assert cells, f"{path.name}: no code cells"
    counts = [c.get("execution_count") for c in cells]
    assert None not in counts, f"{path.name}: unexecuted code cells (execution_count None) at {[i for i, n in enumerate(counts) if n is None]}"
    assert counts == list(range(1, len(cells) + 1)), f"{path.name}: execution counts {counts}, expected 1..{len(cells)} in order (run top to bottom in a fresh kernel)"
    assert any(c.get("outputs") for c in cells), f"{path.name}: no outputs at all; commit it executed"
    errors = [o.get("ename") for c in cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors, f"{path.name}: error outputs {errors}"


def test_no_star_imports(notebook):
    path, nb = notebook
    for i, cell in enumerate(code_cells(nb)):
        for node in ast.walk(python_ast(cell, path)):
            if isinstance(node, ast.ImportFrom) and any(alias.name == "*" for alias in node.names):
                pytest.fail(f"{path.name}: code cell {i} has 'from {node.module} import *'")


def test_first_code_cell_imports_vdepth_and_sets_ci_switch(notebook):
    path, nb = notebook
    cells = [c for c in code_cells(nb) if source(c).strip()]
    tree = python_ast(cells[0], path)
    modules = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    modules += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    assert any(m == "vdepth" or m.startswith("vdepth.") for m in modules), f"{path.name}: the first code cell does not import from vdepth (found {modules})"
    text = source(cells[0])
    calls_setup = "vdepth.notebook" in modules and "setup(" in text  # setup() sets fast from CI / VDEPTH_FAST
    assert calls_setup or ("FAST" in text and "VDEPTH_FAST" in text), \
        f"{path.name}: the first code cell neither calls vdepth.notebook.setup() nor sets FAST from CI / VDEPTH_FAST"


def test_ends_with_assert_cell(notebook):
    path, nb = notebook
    cells = [c for c in nb["cells"] if source(c).strip()]
    last = cells[-1]
    assert last["cell_type"] == "code", f"{path.name}: the last cell is {last['cell_type']}, expected a code cell of asserts"
    asserts = [n for n in python_ast(last, path).body if isinstance(n, ast.Assert)]
    assert asserts, f"{path.name}: the last code cell holds no assert statement"


def test_size_caps(notebook):
    path, nb = notebook
    size = path.stat().st_size
    assert size < MAX_NOTEBOOK_BYTES, f"{path.name}: {size / 1e6:.2f} MB, cap {MAX_NOTEBOOK_BYTES / 1e6:.1f} MB (smaller figures, lower dpi)"
    for i, cell in enumerate(code_cells(nb)):
        for out in cell.get("outputs", []):
            for mime in IMAGE_MIMES:
                data = out.get("data", {}).get(mime)
                if data is None:
                    continue
                raw = len(base64.b64decode("".join(data) if isinstance(data, list) else data))
                assert raw < MAX_IMAGE_BYTES, f"{path.name}: code cell {i} has a {mime} output of {raw / 1e3:.0f} KB (cap {MAX_IMAGE_BYTES / 1e3:.0f} KB)"


def _text_outputs(cell: dict) -> str:
    parts = []
    for out in cell.get("outputs", []):
        text = out.get("text", "")
        parts.append("".join(text) if isinstance(text, list) else text)
        for mime in ("text/plain", "text/markdown", "text/html"):
            data = out.get("data", {}).get(mime, "")
            parts.append("".join(data) if isinstance(data, list) else data)
    return "\n".join(parts)


def test_stored_outputs_show_no_local_path(notebook):
    """A reader has neither this checkout's location nor its data folders: outputs name data folders by
    their variables (``NotebookSetup.without_paths``) and files relative to the checkout."""
    path, nb = notebook
    local = [str(NOTEBOOK_DIR.parent) + "/", "/tmp/", "/home/", "/root/"]
    local += [str(Path(os.environ[v]).resolve()) for v in ("VDEPTH_KITTI_ROOT", "VDEPTH_SPLITS_DIR", "VDEPTH_MAKE3D_DIR")
              if os.environ.get(v)]
    for i, cell in enumerate(code_cells(nb)):
        text = _text_outputs(cell)
        found = [p for p in local if p in text]
        assert not found, f"{path.name}: code cell {i} output shows the local path {found[0]!r}"
