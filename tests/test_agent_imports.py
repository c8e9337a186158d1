"""The edge agent must run on a small board: standard library and msgpack only (zenoh only in node.py)."""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "edge_agent"
CORE = ["protocol", "agent", "actuators", "stiffness", "slots", "errors", "gc_tuning"]
FORBIDDEN = ["numpy", "scipy", "physics_server", "supervisor", "zenoh"]


def test_importing_the_core_loads_no_numerics_and_no_zenoh() -> None:
    code = (
        "import sys, json\n"
        + "".join(f"import edge_agent.{name}\n" for name in CORE)
        + f"print(json.dumps([m for m in {FORBIDDEN!r} if m in sys.modules]))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=PACKAGE.parent)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


@pytest.mark.parametrize("name", CORE)
def test_core_modules_import_only_stdlib_and_msgpack(name: str) -> None:
    allowed = set(sys.stdlib_module_names) | {"msgpack", "edge_agent", "__future__"}
    assert _imported_roots(PACKAGE / f"{name}.py") - allowed == set()
