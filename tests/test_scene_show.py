"""`clnet scene show` names the tunable edge ids an agent is started with: the same ids as
the exported scene file's, in its order."""
import json

from supervisor.cli import main


def test_show_lists_the_exported_scenes_tunable_edges(capsys):
    assert main(["scene", "export", "nonlinear-39"]) == 0
    exported = json.loads(capsys.readouterr().out)
    assert main(["scene", "show", "nonlinear-39", "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert [e["id"] for e in shown["tunable"]] == [str(e) for e in exported["tunable"]]
    assert shown["edges"] == len(exported["edges"]) and shown["nodes"] == len(exported["nodes"])
    assert main(["scene", "show", "nonlinear-39"]) == 0
    text = capsys.readouterr().out
    assert "tunable edge ids (python -m edge_agent --edge ID): " + ", ".join(map(str, exported["tunable"])) in text


def test_show_of_a_missing_scene_is_one_line(capsys):
    assert main(["scene", "show", "no-such-scene"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
