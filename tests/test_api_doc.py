"""docs/API.md is a notebook: its ```python blocks run here in order, in one namespace (one
of them over the bus, whose L must equal the in-process run's to the bit)."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "API.md"


def blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M)


def test_the_doc_has_blocks_and_one_runs_over_the_bus():
    found = blocks(DOC.read_text(encoding="utf-8"))
    assert len(found) >= 8
    assert sum('transport="zenoh"' in b for b in found) == 1


@pytest.mark.slow
def test_the_walk_through_runs_in_order(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a record the doc did not ask for would land here
    monkeypatch.setenv("CLNET_RUNS_DIR", str(tmp_path / "runs"))
    namespace: dict = {"__name__": "api_doc"}
    for i, code in enumerate(blocks(DOC.read_text(encoding="utf-8"))):
        exec(compile(code, f"{DOC.name} block {i + 1}", "exec"), namespace)
    assert namespace["bus"].L_final == namespace["result"].L_final
    assert not (tmp_path / "runs").exists()  # no_record=True everywhere: nothing written
