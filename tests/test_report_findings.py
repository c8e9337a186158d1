"""The smaller findings of issue 23 item 4, each against what the code holds: the scene
format version `clnet scene --help` states, the --fmax metavar, `scene show`'s units, the
plug-in's fixtures as docs/ACTUATORS.md lists them, --run for bus runs only."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from supervisor.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_scene_help_states_the_version_export_writes(capsys):
    from physics_server.scenes.format import VERSION
    assert main(["scene", "--help"]) == 0
    text = capsys.readouterr().out
    assert main(["scene", "export", "symmetry-sim"]) == 0
    import json
    written = json.loads(capsys.readouterr().out)["version"]
    assert written == VERSION and f"format clnet-scene, version {written}," in text


@pytest.mark.parametrize("command", ["train", "relax"])
def test_fmax_shows_its_own_metavar(capsys, command):
    assert main([command, "--help"]) == 0
    text = capsys.readouterr().out
    assert "--fmax FMAX, --ftol FMAX" in text and "FTOL" not in text


def test_scene_show_says_the_unit_or_that_there_is_none(capsys):
    assert main(["scene", "show", "symmetry-sim"]) == 0
    sim = capsys.readouterr().out
    assert "(lengths in simulation units)" in sim.splitlines()[0]
    assert "0 (L1): L 0.75, its range [0.5, 1]" in sim and " 1 in [" not in sim
    assert main(["scene", "show", "symmetry"]) == 0
    lab = capsys.readouterr().out
    assert "(lengths in cm)" in lab.splitlines()[0] and "its range [12, 16] cm" in lab


def _is_fixture(obj) -> bool:
    return hasattr(obj, "_pytestfixturefunction") or type(obj).__name__ == "FixtureFunctionDefinition"


def test_actuators_doc_calls_fixtures_fixtures_and_functions_functions():
    from supervisor import pytest_plugin
    row = next(line for line in (ROOT / "docs" / "ACTUATORS.md").read_text().splitlines() if line.startswith("| tests |"))
    named = re.findall(r"`(?:from \S+ import )?(\w+)\(", row)
    assert {"clnet_run", "inproc_summary"} <= set(named)
    for name in set(named):
        obj = getattr(pytest_plugin, name)
        said = row[:row.index(f"`{name}(")]
        kind = "fixture" if said.rstrip().endswith("fixture") else "import"
        assert (kind == "fixture") == _is_fixture(obj), name
    assert f"import inproc_summary" in row


def test_run_is_refused_in_process_in_one_line(capsys):
    assert main(["train", "motion-divider", "--run", "r1", "--no-record"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["clnet train: --run names a bus run (its keys clnet/ID/...): add --transport zenoh"]
