"""The dependency order of docs/architecture.md, enforced on every import in the package, lazy ones included.

A module may import only from its own layer or the layers above it (lower numbers); the command layer, the
pictures and the command line sit at the bottom, so nothing in the core can reach them.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import fluorotwin

PACKAGE = Path(fluorotwin.__file__).parent

# docs/architecture.md, "Layers": the first matching prefix of the dotted name below the package decides.
LAYERS = {
    "_checks": 0, "anatomy": 0,
    "geometry": 1,
    "grid": 2, "views": 2, "pixels": 2,
    "boxes": 3, "reconstruction": 3, "fallback": 3, "uncertainty": 3,
    "_kernels": 4, "backproject": 4,
    "segment": 5,
    "estimators": 6,
    "twin": 7,
    "phantom": 8, "metrics": 8, "io": 8, "evaluate": 8,
    "viz": 9, "command": 9, "pipeline": 9, "demo": 9, "cli": 9, "__main__": 9,
}


def _layer(dotted: str) -> int | None:
    parts = dotted.split(".")
    if parts[0] != "fluorotwin" or len(parts) == 1:
        return None
    return LAYERS[parts[1]]


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


# Notebook picture hooks (`_repr_png_`, `_repr_html_`) of core objects may import the pictures module
# lazily: it is what a notebook asks them for, and nothing else of the core can reach it.
PICTURE_HOOKS = ("_repr_png_", "_repr_html_")


def _hook_nodes(tree: ast.AST) -> set[int]:
    return {id(n) for f in ast.walk(tree) if isinstance(f, ast.FunctionDef) and f.name in PICTURE_HOOKS
            for n in ast.walk(f) if isinstance(n, ast.ImportFrom) and (n.module or "").endswith("viz")}


def _imports(path: Path) -> list[str]:
    """Every fluorotwin module a file imports, at any depth of the file (functions included), except the
    pictures module in notebook hooks (`PICTURE_HOOKS`)."""
    package_parts = _module_name(path).split(".")
    if path.name != "__init__.py":
        package_parts = package_parts[:-1]
    names = []
    tree = ast.parse(path.read_text())
    hooks = _hook_nodes(tree)
    for node in ast.walk(tree):
        if id(node) in hooks:
            continue
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:  # resolve relative imports against the file's package
                base = package_parts[: len(package_parts) - node.level + 1]
                module = ".".join([*base, module]) if module else ".".join(base)
            names.append(module)
            # `from . import x` and `from .pkg import sub` name modules through their aliases.
            for alias in node.names:
                where = PACKAGE.parent / Path(*f"{module}.{alias.name}".split("."))
                if where.with_suffix(".py").exists() or where.is_dir():
                    names.append(f"{module}.{alias.name}")
    return [n for n in names if n.startswith("fluorotwin.") or n == "fluorotwin"]


def _package_files() -> list[Path]:
    return [p for p in PACKAGE.rglob("*.py") if p != PACKAGE / "__init__.py"]


def test_every_module_has_a_layer():
    unknown = [str(p.relative_to(PACKAGE)) for p in _package_files() if _layer(_module_name(p)) is None]
    assert not unknown


def test_imports_follow_the_layers():
    offenders = {}
    for path in _package_files():
        own = _layer(_module_name(path))
        bad = [name for name in _imports(path) if name != "fluorotwin" and _layer(name) > own]
        if bad:
            offenders[str(path.relative_to(PACKAGE))] = bad
    assert not offenders


def test_the_core_never_imports_the_command_layer_or_pictures():
    core = [p for p in _package_files() if _layer(_module_name(p)) <= 8]
    assert len(core) > 20
    offenders = {str(p.relative_to(PACKAGE)): [n for n in _imports(p) if _layer(n) == 9] for p in core}
    assert not {k: v for k, v in offenders.items() if v}


def test_the_check_sees_relative_and_lazy_imports():
    assert "fluorotwin.command.actions" in _imports(PACKAGE / "command" / "assistant.py")
    # DigitalTwin imports the fusion entry point inside a method; its notebook hook's viz import is exempt.
    assert "fluorotwin.backproject" in _imports(PACKAGE / "twin.py")
    assert "fluorotwin.viz" not in _imports(PACKAGE / "twin.py")
    assert "from .viz import scene_html" in (PACKAGE / "twin.py").read_text()


def test_import_fluorotwin_is_light():
    # (multiprocessing is not in the list: `import torch` loads it.)
    heavy = ["fluorotwin.evaluate", "fluorotwin.phantom", "fluorotwin.io", "fluorotwin.metrics",
             "fluorotwin.viz", "fluorotwin.command", "fluorotwin.segment.oracle",
             "fluorotwin.segment.fluorosam", "fluorotwin.geometry.carm", "pydantic", "scipy.ndimage",
             "scipy.stats", "matplotlib",
             "numba"]
    code = f"import sys, fluorotwin; print([m for m in {heavy!r} if m in sys.modules])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    # ...and the lazy names still resolve.
    assert fluorotwin.phantom.torso is not None and fluorotwin.io.to_json is not None
    assert fluorotwin.CArmPose is fluorotwin.carm.CArmPose is fluorotwin.geometry.CArmPose
