"""The edge agent must run on a small board, and its roles show as subpackages.

core, protocol and actuators (and errors.py) import the standard library and msgpack only
(an actuator's own driver package, such as pyserial, lazily inside the plug-in); zenoh only
in bus/; numpy only in bank/, which a one-edge agent never imports.
"""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "edge_agent"
BOARD_ROLES = ["core", "protocol", "actuators"]  # what a one-edge agent beside a motor loads
ROLES = BOARD_ROLES + ["bus", "bank"]
FORBIDDEN = ["numpy", "scipy", "physics_server", "supervisor", "zenoh"]


def _modules(role: str) -> list[Path]:
    return sorted((PACKAGE / role).glob("*.py"))


def _dotted(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_the_package_is_its_roles() -> None:
    flat = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert flat == ["__init__.py", "__main__.py", "errors.py"]
    assert sorted(p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__") == sorted(ROLES)


def test_importing_what_a_board_needs_loads_no_numerics_and_no_zenoh() -> None:
    names = [_dotted(p) for role in BOARD_ROLES for p in _modules(role)] + ["edge_agent.errors",
                                                                           "edge_agent.bus.gc_tuning"]
    code = ("import sys, json\n" + "".join(f"import {name}\n" for name in names)
            + f"print(json.dumps([m for m in {FORBIDDEN!r} if m in sys.modules]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=PACKAGE.parent)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def _imported_roots(path: Path, top_level_only: bool = False) -> set[str]:
    roots = set()
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


STDLIB = set(sys.stdlib_module_names) | {"msgpack", "edge_agent", "__future__"}


@pytest.mark.parametrize("path", [p for r in BOARD_ROLES for p in _modules(r)] + [PACKAGE / "errors.py"],
                         ids=lambda p: _dotted(p))
def test_board_modules_import_only_stdlib_and_msgpack_at_top_level(path: Path) -> None:
    assert _imported_roots(path, top_level_only=True) - STDLIB == set()


@pytest.mark.parametrize("role", ROLES)
def test_numpy_only_in_the_bank_and_zenoh_only_in_the_bus(role: str) -> None:
    for path in _modules(role):
        roots = _imported_roots(path)
        assert "scipy" not in roots and "physics_server" not in roots and "supervisor" not in roots, path
        if role != "bank":  # the bus node may probe for numpy inside a function, never at top level
            assert "numpy" not in (_imported_roots(path, top_level_only=True) if role == "bus" else roots), path
        if role != "bus":
            assert "zenoh" not in roots, path
