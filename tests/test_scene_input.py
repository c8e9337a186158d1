"""Malformed scene files: one line on stderr, exit 2, no traceback, in every command that
reads a scene (issue 22 item 5); the physical ranges of docs/SCENES.md; empty edge ids."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from physics_server.errors import SceneError
from physics_server.scenes import SCENES, build_scene, read_scene_file, scene_to_dict, write_scene_file
from physics_server.scenes import ranges

PY = sys.executable
DEPTH = 100_000


def _symmetry() -> dict:
    return scene_to_dict(build_scene("symmetry-sim"))


def _with(path: list, value) -> bytes:
    d = _symmetry()
    *head, last = path
    target = d
    for key in head:
        target = target[key]
    target[last] = value
    return json.dumps(d).encode()


MALFORMED = {
    "deep-nesting": b"[" * DEPTH + b"]" * DEPTH,
    "deep-inside-a-valid-key": _with(["description"], json.loads("[" * 500 + "]" * 500)),
    "not-utf8": bytes(range(128, 256)) * 4,
    "coordinate-1e308": _with(["nodes", 1, "x", 0], 1e308),
    "integer-of-400-digits": _with(["edges", 0, "k"], 10 ** 400),
    "integer-of-5000-digits": b'{"format": "clnet-scene", "version": 2, "nodes": [1' + b"0" * 5000 + b"]}",
    "stiffness-1e300": _with(["edges", 0, "k"], 1e300),
}

COMMANDS = {
    "clnet train": [PY, "-m", "supervisor.cli", "train", "{scene}", "--steps", "1"],
    "clnet train --transport zenoh": [PY, "-m", "supervisor.cli", "train", "{scene}", "--steps", "1",
                                      "--transport", "zenoh"],
    "clnet relax": [PY, "-m", "supervisor.cli", "relax", "{scene}"],
    "clnet scene show": [PY, "-m", "supervisor.cli", "scene", "show", "{scene}"],
    "clnet lab": [PY, "-m", "supervisor.cli", "lab", "{scene}", "--rehearse", "--transport", "inproc"],
    "python -m physics_server": [PY, "-m", "physics_server", "--scene", "{scene}", "--run", "bad",
                                 "--connect", "tcp/127.0.0.1:9"],
    "python -m supervisor": [PY, "-m", "supervisor", "{scene}", "--run", "bad", "--connect", "tcp/127.0.0.1:9"],
}


def _assert_one_line_exit_2(argv: list[str], cwd: Path) -> str:
    env = {**os.environ, "TMPDIR": str(cwd)}  # a bus run's sweep sees only this test's temp dir
    proc = subprocess.run(argv, capture_output=True, text=True, cwd=cwd, timeout=120, env=env)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    return lines[0]


# through every command: the three and a number Python cannot make a float of; the
# others in process below (each command reads scenes with the same read_scene_file)
THROUGH_COMMANDS = ["deep-nesting", "not-utf8", "coordinate-1e308", "integer-of-400-digits"]


@pytest.mark.parametrize("kind", list(MALFORMED))
def test_every_malformed_file_is_one_scene_error_line(kind, tmp_path):
    scene = tmp_path / f"{kind}.json"
    scene.write_bytes(MALFORMED[kind])
    with pytest.raises(SceneError) as err:
        read_scene_file(scene)
    assert "\n" not in str(err.value) and len(str(err.value)) < 400


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("kind", THROUGH_COMMANDS)
def test_a_malformed_scene_file_is_one_exit_2_line(command, kind, tmp_path):
    scene = tmp_path / f"{kind}.json"
    scene.write_bytes(MALFORMED[kind])
    line = _assert_one_line_exit_2([a.replace("{scene}", str(scene)) for a in COMMANDS[command]], tmp_path)
    assert len(line) < 400
    assert not list(tmp_path.glob("runs")), "nothing recorded for a scene that cannot be read"


@pytest.mark.parametrize("argv", [["--edge", ""], ["--edges", ""], ["--edges", "1,,2"]])
def test_an_empty_edge_id_is_refused(argv, tmp_path):
    line = _assert_one_line_exit_2([PY, "-m", "edge_agent", *argv, "--run", "r", "--connect", "tcp/127.0.0.1:9"],
                                   tmp_path)
    assert "edge ''" in line


# --- the ranges, in process --------------------------------------------------------------------

BEYOND = [  # (field path, value just beyond its documented range)
    (["nodes", 1, "x", 1], -ranges.MAX_LENGTH * 1.01),
    (["edges", 0, "k"], ranges.MAX_STIFFNESS * 1.01),
    (["edges", 0, "l"], ranges.MAX_LENGTH * 1.01),
    (["edges", 2, "L"], ranges.MAX_LENGTH * 1.01),
    (["edges", 2, "range"], [0.5, ranges.MAX_LENGTH * 2]),
    (["task_sets", "two-output", 0, "inputs", 0, "value"], ranges.MAX_LENGTH * 1.01),
    (["task_sets", "two-output", 0, "outputs", 0, "target"], -ranges.MAX_LENGTH * 1.01),
    (["defaults", "alpha"], ranges.MAX_RATE * 1.01),
    (["defaults", "eta"], ranges.MAX_RATE * 1.01),
    (["defaults", "steps"], ranges.MAX_STEPS + 1),
    (["defaults", "ftol"], ranges.MAX_FORCE * 1.01),
]


def _path_text(path: list) -> str:
    out = ""
    for key in path:
        out += f"[{key}]" if isinstance(key, int) else (f".{key}" if out else key)
    return out


@pytest.mark.parametrize("path,value", BEYOND, ids=[_path_text(p) for p, _ in BEYOND])
def test_a_number_beyond_its_range_is_refused_naming_the_field(path, value, tmp_path):
    file = tmp_path / "s.json"
    file.write_bytes(_with(path, value))
    with pytest.raises(SceneError, match="physical range") as err:
        read_scene_file(file)
    where = _path_text(path) + ("[1]" if path[-1] == "range" else "")
    assert str(err.value).startswith(f"{where}: ")


def test_a_value_at_its_limit_is_taken(tmp_path):
    file = tmp_path / "s.json"
    file.write_bytes(_with(["defaults", "alpha"], ranges.MAX_RATE))
    assert read_scene_file(file).defaults["alpha"] == ranges.MAX_RATE


@pytest.mark.parametrize("name", list(SCENES))
def test_every_builtin_scene_lies_within_the_ranges(name, tmp_path):
    scene = build_scene(name)
    write_scene_file(scene, tmp_path / "s.json")
    assert json.dumps(scene_to_dict(read_scene_file(tmp_path / "s.json"))) == json.dumps(scene_to_dict(scene))


def test_depth_is_counted_without_recursion():
    deep: list = []
    for _ in range(DEPTH):
        deep = [deep]
    assert ranges.depth(deep) == ranges.MAX_DEPTH + 1  # stops counting just past the limit
    assert ranges.depth({"a": [1, {"b": []}]}) == 4
