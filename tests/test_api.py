"""clnet's Python API: the CLI's options by the CLI's names (read from its parsers), refused
at once when unknown or out of range, and the CLI's results (a `clnet train` process is the
reference, to the bit)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

import clnet
from clnet.api import TERMINAL, train_command


def _cli_long_options(command: str) -> set[str]:
    """The long options of the installed CLI's subcommand, from its own parser."""
    from supervisor.cli import build_parser
    root = build_parser(command)
    sub = next(a for a in root._actions if hasattr(a, "choices") and isinstance(a.choices, dict))
    return {s[2:].replace("-", "_") for a in sub.choices[command]._actions for s in a.option_strings
            if s.startswith("--")} - {"scene", "help"}


def test_the_train_options_are_the_cli_s():
    assert set(train_command().names) == _cli_long_options("train") - set(TERMINAL)
    assert {"steps", "alpha", "eta", "seed", "transport", "run", "fmax", "ftol", "out", "no_record"} <= \
        set(train_command().names)


def test_an_unknown_option_is_a_type_error_naming_it_and_the_near_one():
    with pytest.raises(TypeError, match=r"unknown option 'max_steps'; did you mean 'steps'"):
        clnet.train("symmetry-sim", max_steps=3)
    with pytest.raises(TypeError, match="unknown option 'json'"):
        clnet.train("symmetry-sim", json=True)  # about the terminal: the API returns the result


@pytest.mark.parametrize("options, said", [
    (dict(steps=0), r"steps: must be >= 1, got 0"),
    (dict(steps=2.5), r"steps: expected a whole number, got '2.5'"),
    (dict(eta=1.5), r"eta: must be in \(0, 1\], got 1.5"),
    (dict(solver="cg"), r"solver: invalid choice: 'cg'"),
    (dict(transport="mqtt"), r"transport: invalid choice: 'mqtt'"),
    (dict(noise="loud"), r"noise: expected a sigma >= 0 or one of lab"),
])
def test_a_bad_value_is_a_value_error_naming_the_option_and_its_range(options, said):
    with pytest.raises(ValueError, match=said):
        clnet.train("symmetry-sim", **options)


def test_a_flag_takes_a_bool_and_a_value_option_no_bool():
    with pytest.raises(TypeError, match="'no_quantize' is a flag"):
        clnet.train("symmetry-sim", no_quantize=1)
    with pytest.raises(TypeError, match="'steps' takes a value"):
        clnet.train("symmetry-sim", steps=True)


def test_train_equals_the_cli_process_to_the_bit(tmp_path):
    cli = subprocess.run([sys.executable, "-m", "supervisor.cli", "train", "symmetry-sim", "--seed", "2",
                          "--steps", "4", "--json", "--no-record"], capture_output=True, text=True, cwd=tmp_path,
                         check=True)
    reference = json.loads(cli.stdout.strip().splitlines()[-1])
    got = clnet.train("symmetry-sim", seed=2, steps=4, no_record=True)
    assert got.L_final == reference["L_final"] and got.error_final == reference["error_final"]
    assert got.halted == reference["halted"] == "step-limit" and got.exit_status == 0
    assert [row["step"] for row in got.steps] == [1, 2, 3, 4]
    assert got.record is None and got.summary["record"] is None and "record" not in got.report


def test_a_record_where_out_says(tmp_path):
    got = clnet.train("motion-divider", steps=3, out=str(tmp_path / "r"))
    assert got.record == tmp_path / "r" and (tmp_path / "r" / "summary.json").is_file()
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["L_final"] == got.L_final
    with pytest.raises(ValueError, match="holds the record of an earlier run"):
        clnet.train("motion-divider", steps=3, out=str(tmp_path / "r"))  # never overwritten


def test_a_built_scene_takes_no_size_and_a_dict_scene_trains():
    with pytest.raises(ValueError, match="size: the scene is built already"):
        clnet.train(clnet.load_scene("random", size=60, seed=1), size=80)
    from physics_server.scenes import scene_to_dict
    d = scene_to_dict(clnet.load_scene("motion-divider"))
    assert clnet.train(d, steps=2, no_record=True).L_final == \
        clnet.train("motion-divider", steps=2, no_record=True).L_final


def test_load_scene_takes_scene_export_s_options_and_names_a_bad_one():
    assert clnet.load_scene("random", size=60, seed=1).network.n_edges == \
        clnet.load_scene("random", size=60, seed=1).network.n_edges
    with pytest.raises(ValueError, match="learn: invalid choice"):
        clnet.load_scene("symmetry-sim", learn="x")
    with pytest.raises(ValueError, match="unknown scene 'symetry'"):
        clnet.load_scene("symetry")


def test_run_is_for_bus_runs():
    with pytest.raises(ValueError, match="--run names a bus run.*--transport zenoh"):
        clnet.train("symmetry-sim", run="r1", steps=1, no_record=True)
    with pytest.raises(ValueError, match="--run 'a/b' is not 1-64 characters"):
        clnet.train("symmetry-sim", run="a/b", transport="zenoh", steps=1, no_record=True)


def test_relax_is_clnet_relax_json():
    state = clnet.relax("symmetry-sim", state="free", solver="newton")
    assert state.success and state.state == "free" and len(state.edge_lengths) == 5
    with pytest.raises(ValueError, match="task"):
        clnet.relax("symmetry-sim", task="nope")


def test_agents_of_another_run_id_are_refused():
    from physics_server.measure import Physics
    from supervisor.runtime.inproc import InProcTransport, TrainConfig, Trainer, make_agents
    scene = clnet.load_scene("motion-divider")
    config = TrainConfig.from_scene(scene, max_steps=2)
    physics = Physics(scene)
    with pytest.raises(ValueError, match=r"made for run 'r2' but TrainConfig.run is 'inproc'"):
        Trainer(physics, InProcTransport(make_agents("r2", physics.tunable)), scene.tasks(), config)


def test_a_dict_scene_loads_with_a_seeded_draw_as_its_file_would(tmp_path):
    from physics_server.scenes import load_scene, scene_to_dict, write_scene_file
    d = scene_to_dict(load_scene("symmetry-sim"))
    write_scene_file(load_scene("symmetry-sim"), tmp_path / "s.json")
    drawn = clnet.load_scene(d, seed=4)
    assert drawn.network.L.tolist() == load_scene(tmp_path / "s.json", seed=4).network.L.tolist()
    assert drawn.network.L.tolist() != clnet.load_scene(d).network.L.tolist()


def test_clnet_depends_on_the_others_and_not_the_other_way_round():
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    for package in ("physics_server", "supervisor", "edge_agent"):
        for path in (root / package).rglob("*.py"):
            text = path.read_text(encoding="utf-8")
            assert "import clnet" not in text and "from clnet" not in text, path


def test_charts_are_drawn_only_into_a_record_that_is_kept(tmp_path, monkeypatch):
    import os

    from supervisor.studies import plots
    drawn = []
    monkeypatch.setattr(plots, "available", lambda: True)
    monkeypatch.setattr(plots, "plot_run", lambda rows, out_dir, **kw: drawn.append(out_dir) or [])
    monkeypatch.delenv("CLNET_CHARTS", raising=False)
    clnet.train("motion-divider", steps=2, no_record=True)
    assert drawn == [] and "CLNET_CHARTS" not in os.environ  # switched off for the call only
    kept = clnet.train("motion-divider", steps=2, out=str(tmp_path / "r"))
    assert drawn == [tmp_path / "r"] and kept.record == tmp_path / "r"


def test_clnet_charts_0_writes_a_record_without_charts_and_says_so(tmp_path, monkeypatch, capsys):
    from supervisor.cli import main
    monkeypatch.setenv("CLNET_CHARTS", "0")
    assert main(["train", "motion-divider", "--steps", "2", "--out", str(tmp_path / "r")]) == 0
    assert "no charts (CLNET_CHARTS=0)" in capsys.readouterr().out and not list((tmp_path / "r").glob("*.png"))


def test_a_rule_the_cli_gained_is_an_api_option_with_its_refusals():
    got = clnet.train("symmetry-sim", rule="temporal", steps=3, no_record=True)
    assert got.halted == "period-limit" and len(got.L_final) == 5 and "temporal rule: 3 periods" in got.report
    over_the_bus = clnet.train("symmetry-sim", rule="temporal", transport="zenoh", steps=3, no_record=True)
    assert over_the_bus.L_final == got.L_final   # the temporal rule over the bus: the same L to the bit
    with pytest.raises(ValueError, match="ticks must be an integer"):
        clnet.train("symmetry-sim", rule="temporal", transport="zenoh", ticks=1, no_record=True)
