"""Architecture: vdepth is built in layers, and a module imports only from its own layer or the ones below.

Nothing is run: every file of the package is parsed with ``ast`` and every import is read -- at module
level and inside functions, absolute (``vdepth.x``) and relative (``.x``, ``..x``), and
``importlib.import_module("vdepth.x")`` with a literal name. Importing ``vdepth.a.b`` also imports the
packages ``vdepth`` and ``vdepth.a``, so those count too. The layers are the data in ``LAYERS``; a new
module must be placed in one of them, no module may be longer than ``MAX_LINES`` (one job per module),
and the import graph has no cycle, within a layer either. The checker is tested on planted trees, so
that it cannot pass by finding nothing.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "vdepth"

# Bottom to top. A module may import from its own layer and from the layers above it in this list.
LAYERS: list[tuple[str, list[str]]] = [
    ("foundations: numpy and torch helpers, no networks",
     ["vdepth", "vdepth.atomic", "vdepth.errors", "vdepth.geometry", "vdepth.image", "vdepth.metrics", "vdepth.viz",
      "vdepth.notebook"]),
    ("sampling and networks", ["vdepth.warp", "vdepth.resnet", "vdepth.nets", "vdepth.inference_net", "vdepth.ensemble",
                               "vdepth.zoomed_views"]),
    ("losses", ["vdepth.losses"]),
    ("data", ["vdepth.data", "vdepth.data.augment", "vdepth.data.download", "vdepth.data.hints", "vdepth.data.kitti",
              "vdepth.data.linked_root", "vdepth.data.occluder", "vdepth.data.poses", "vdepth.data.prepare", "vdepth.data.sgbm", "vdepth.data.snippets",
              "vdepth.data.splits", "vdepth.data.mat5", "vdepth.data.make3d", "vdepth.data.cityscapes",
              # the synthetic world, as one module or as the package it is being split into
              "vdepth.synthetic", "vdepth.synthetic.*"]),
    ("a run's description and its files", ["vdepth.config", "vdepth.models", "vdepth.checkpoint"]),
    ("training", ["vdepth.training", "vdepth.training.datasets", "vdepth.training.distributed",
                  "vdepth.training.ema", "vdepth.training.logs", "vdepth.training.step", "vdepth.training.bn_stats",
                  "vdepth.training.validation", "vdepth.train"]),
    ("using a trained model", ["vdepth.inference", "vdepth.per_drive", "vdepth.pose_scale", "vdepth.pose_refine", "vdepth.pose_eval", "vdepth.evaluate", "vdepth.predict", "vdepth.stereo_reference",
                               "vdepth.make3d_eval", "vdepth.export", "vdepth.onnx_backend", "vdepth.adapt"]),
    ("jobs a user starts", ["vdepth.run_folder", "vdepth.runs", "vdepth.members", "vdepth.demo_eval", "vdepth.crossval", "vdepth.demo_report", "vdepth.demo", "vdepth.ablate", "vdepth.cli"]),
]

MAX_LINES = 500
# Allowance: the synthetic world (vdepth/synthetic.py, 1272 lines) is being split into the package
# vdepth/synthetic/ by separate work; until that lands, neither form is held to MAX_LINES.
LONG_ALLOWED = ("vdepth/synthetic.py", "vdepth/synthetic/")


# --------------------------------------------------------------------------------------------
# The checker
# --------------------------------------------------------------------------------------------

def package_modules(root: Path, package: str) -> dict[str, Path]:
    """``{dotted name: file}`` of every module of ``package`` under ``root`` (a package is its ``__init__``)."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imported_modules(name: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, int]]:
    """``(module, line)`` for every import in ``path`` (module ``name``) of a module in ``modules``."""
    here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]  # the package of relative imports
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(here[:len(here) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module
            # "from a import b": the module a.b when there is one, else the name b of module a
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and getattr(node.func, "attr", getattr(node.func, "id", None)) in ("import_module", "__import__")):
            targets = [node.args[0].value]
        else:
            continue
        found += [(t, node.lineno) for t in targets if t in modules or any(m.startswith(t + ".") for m in modules)]
    return found


def layer_of(module: str, layers) -> int | None:
    """Index of the layer that lists ``module`` (``"pkg.sub.*"`` matches every module under ``pkg.sub``)."""
    for i, (_, names) in enumerate(layers):
        if any(module == n or (n.endswith(".*") and module.startswith(n[:-1])) for n in names):
            return i
    return None


def _with_parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts) + 1)]


def upward_imports(root: Path, package: str, layers) -> list[str]:
    """Every import of a module from a layer above the importing module's own, as ``file:line: ...``."""
    modules = package_modules(root, package)
    bad = []
    for name, path in modules.items():
        mine = layer_of(name, layers)
        if mine is None:
            continue  # unplaced_modules reports it
        for target, line in imported_modules(name, path, modules):
            for t in _with_parents(target):
                theirs = layer_of(t, layers)
                if theirs is not None and theirs > mine:
                    bad.append(f"{path.relative_to(root)}:{line}: {name} (layer {mine + 1}, {layers[mine][0]}) "
                               f"imports {t} (layer {theirs + 1}, {layers[theirs][0]})")
    return sorted(set(bad))


def unplaced_modules(root: Path, package: str, layers) -> list[str]:
    return [name for name in package_modules(root, package) if layer_of(name, layers) is None]


def import_cycles(root: Path, package: str) -> list[list[str]]:
    """The import cycles between modules (a package importing its own submodules is no cycle by itself)."""
    modules = package_modules(root, package)
    graph = {name: sorted({t for t, _ in imported_modules(name, path, modules) if t != name and t in modules})
             for name, path in modules.items()}
    cycles, state = [], {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "open"
        for nxt in graph[node]:
            if state.get(nxt) == "open":
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = "done"

    for name in graph:
        if name not in state:
            visit(name, [name])
    return cycles


def long_modules(root: Path, package: str, max_lines: int, allowed=()) -> list[str]:
    out = []
    for path in package_modules(root, package).values():
        rel = path.relative_to(root).as_posix()
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n > max_lines and not any(rel == a or (a.endswith("/") and rel.startswith(a)) for a in allowed):
            out.append(f"{rel}: {n} lines")
    return out


# --------------------------------------------------------------------------------------------
# The package
# --------------------------------------------------------------------------------------------

def test_no_module_imports_from_a_layer_above_its_own():
    bad = upward_imports(REPO, PACKAGE, LAYERS)
    assert not bad, "imports that go up the layers (move the code down, or the import into a higher module):\n" + \
        "\n".join(bad)


def test_every_module_is_placed_in_a_layer():
    missing = unplaced_modules(REPO, PACKAGE, LAYERS)
    assert not missing, f"modules in no layer: {missing}; add each to LAYERS in {Path(__file__).name}"
    listed = [n for _, names in LAYERS for n in names if not n.endswith(".*")]
    assert len(listed) == len(set(listed)), "a module is listed in two layers"
    stale = [n for n in listed if n not in package_modules(REPO, PACKAGE)]
    assert not stale, f"LAYERS names modules that do not exist: {stale}"


def test_no_import_cycles():
    assert import_cycles(REPO, PACKAGE) == []


def test_no_module_is_longer_than_the_limit():
    assert long_modules(REPO, PACKAGE, MAX_LINES, LONG_ALLOWED) == []


def test_the_old_cycle_is_gone():
    """The cycle this test was written against: evaluate -> train -> data.snippets -> data.hints ->
    stereo_reference -> evaluate. Each link that went up is now an import of a lower layer."""
    modules = package_modules(REPO, PACKAGE)
    imports = {n: {t for t, _ in imported_modules(n, p, modules)} for n, p in modules.items()}
    assert "vdepth.train" not in imports["vdepth.evaluate"] and "vdepth.evaluate" not in imports["vdepth.train"]
    assert "vdepth.stereo_reference" not in imports["vdepth.data.hints"]
    assert "vdepth.data.sgbm" in imports["vdepth.data.hints"] and "vdepth.data.sgbm" in imports["vdepth.stereo_reference"]


# --------------------------------------------------------------------------------------------
# The checker on planted trees
# --------------------------------------------------------------------------------------------

PLANTED_LAYERS = [("low", ["pkg", "pkg.low", "pkg.sub", "pkg.sub.leaf"]), ("high", ["pkg.high", "pkg.top"])]


def _tree(root: Path, files: dict[str, str]) -> Path:
    for rel, text in {"pkg/__init__.py": "", "pkg/sub/__init__.py": "", "pkg/high.py": "X = 1\n",
                      "pkg/top.py": "from .high import X\n", **files}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def test_a_clean_tree_passes(tmp_path):
    root = _tree(tmp_path, {"pkg/low.py": "import os\n", "pkg/sub/leaf.py": "from .. import low\nfrom ..low import os\n"})
    assert upward_imports(root, "pkg", PLANTED_LAYERS) == []
    assert unplaced_modules(root, "pkg", PLANTED_LAYERS) == [] and import_cycles(root, "pkg") == []


@pytest.mark.parametrize("source, line", [
    ("from .high import X\n", 1),                                       # relative, module level
    ("import os\n\n\ndef f():\n    from pkg.high import X\n", 5),       # absolute, inside a function
    ("from . import high\n", 1),                                        # a submodule by name
    ("import pkg.high as h\n", 1),
    ("class C:\n    def m(self):\n        import importlib\n        return importlib.import_module('pkg.high')\n", 4),
])
def test_a_planted_upward_import_is_caught(tmp_path, source, line):
    root = _tree(tmp_path, {"pkg/low.py": source, "pkg/sub/leaf.py": ""})
    bad = upward_imports(root, "pkg", PLANTED_LAYERS)
    assert len(bad) == 1 and bad[0].startswith(f"pkg/low.py:{line}: pkg.low (layer 1, low) imports pkg.high (layer 2")


def test_a_planted_upward_import_two_levels_up_is_caught(tmp_path):
    root = _tree(tmp_path, {"pkg/low.py": "", "pkg/sub/leaf.py": "def f():\n    from ..top import X\n"})
    assert upward_imports(root, "pkg", PLANTED_LAYERS) == [
        "pkg/sub/leaf.py:2: pkg.sub.leaf (layer 1, low) imports pkg.top (layer 2, high)"]


def test_an_unplaced_module_a_cycle_and_a_long_module_are_caught(tmp_path):
    root = _tree(tmp_path, {"pkg/low.py": "from .sub import leaf\n", "pkg/sub/leaf.py": "from .. import low\n",
                            "pkg/new.py": "\n" * 12})
    assert unplaced_modules(root, "pkg", PLANTED_LAYERS) == ["pkg.new"]
    assert import_cycles(root, "pkg") == [["pkg.low", "pkg.sub.leaf", "pkg.low"]]
    assert long_modules(root, "pkg", 10) == ["pkg/new.py: 12 lines"]
    assert long_modules(root, "pkg", 10, allowed=("pkg/new.py",)) == []
