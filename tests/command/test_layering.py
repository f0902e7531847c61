"""The core never imports the command layer (DESIGN.md §1: dependencies point one way)."""

from __future__ import annotations

import ast
from pathlib import Path

import fluorotwin

PACKAGE = Path(fluorotwin.__file__).parent


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level:  # resolve relative imports against the file's package
                parts = path.relative_to(PACKAGE.parent).with_suffix("").parts[:-node.level]
                module = ".".join([*parts, module]) if module else ".".join(parts)
            names += [module] + [f"{module}.{alias.name}" for alias in node.names]
    return names


def test_core_modules_do_not_import_command():
    # The package's public face (__init__.py) and the CLI sit above the core and may use the layer.
    core = [p for p in PACKAGE.rglob("*.py") if "command" not in p.relative_to(PACKAGE).parts
            and p.relative_to(PACKAGE).as_posix() not in ("__init__.py", "cli.py")]
    assert len(core) > 5
    offenders = {str(p.relative_to(PACKAGE)): [n for n in _imports(p) if n.startswith("fluorotwin.command")]
                 for p in core}
    assert not {k: v for k, v in offenders.items() if v}


def test_the_check_sees_relative_imports():
    module = PACKAGE / "command" / "assistant.py"
    assert "fluorotwin.command.actions" in _imports(module)
