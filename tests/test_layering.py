"""The lines docs/ARCHITECTURE.md says are never crossed, checked in a fresh interpreter."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _loaded_after(imports: list[str], watch: list[str]) -> list[str]:
    code = ("import sys, json\n" + "".join(f"import {m}\n" for m in imports)
            + f"print(json.dumps([m for m in {watch!r} if m in sys.modules]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_physics_core_imports_no_zenoh_and_no_plotting():
    core = ["physics_server.network", "physics_server.energy", "physics_server.solvers",
            "physics_server.scenes", "physics_server.measure", "physics_server.generate"]
    assert _loaded_after(core, ["zenoh", "matplotlib"]) == []


@pytest.mark.parametrize("module", ["supervisor.runtime.phases", "supervisor.runtime.halting", "supervisor.runtime.inproc"])
def test_learning_core_imports_no_zenoh_and_no_plotting(module):
    assert _loaded_after([module], ["zenoh", "matplotlib"]) == []
