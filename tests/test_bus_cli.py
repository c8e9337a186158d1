"""Entry points, configuration and the agent's state file, without a bus."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from edge_agent import protocol as p
from edge_agent.core.agent import EdgeAgent
from edge_agent.errors import AgentStateError
from edge_agent.bus.node import SLOT_BYTES, StateFile, load_agent, state_path
from edge_agent.bus.zenoh_config import ConfigError, zenoh_config


@pytest.mark.parametrize("module", ["edge_agent", "physics_server", "supervisor", "supervisor.runtime.router"])
def test_every_entry_point_answers_help(module):
    out = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "usage:" in out.stdout and "--config" in out.stdout


def test_the_agent_process_imports_no_numerics():
    code = ("import sys, json, edge_agent.bus.node, edge_agent.__main__, edge_agent.bus.zenoh_config\n"
            "print(json.dumps([m for m in ('numpy', 'scipy', 'physics_server', 'supervisor') if m in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_shortcuts_are_written_over_the_config_file(tmp_path):
    path = tmp_path / "z.json5"
    path.write_text('{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:1"] } }')
    conf = zenoh_config(str(path), connect=["tcp/127.0.0.1:2"], listen=["tcp/127.0.0.1:3"], mode="client")
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:2"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:3"]
    default = zenoh_config(connect=["tcp/127.0.0.1:2"])
    assert json.loads(default.get_json("mode")) == "client"
    assert json.loads(default.get_json("scouting/multicast/enabled")) is False


def test_a_bad_config_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.json5"):
        zenoh_config(str(tmp_path / "nope.json5"))
    with pytest.raises(ConfigError, match="--mode"):
        zenoh_config(mode="server")


def configured(run="r", edge="3", L=1.0) -> EdgeAgent:
    agent = EdgeAgent(run, edge)
    agent.handle(p.Configure(run=run, step=0, edge=edge, alpha=0.5, L=L, L_min=0.0, L_max=2.0, quantum=0.0))
    return agent


def test_state_file_survives_a_torn_write_with_the_last_complete_snapshot(tmp_path):
    path = state_path(tmp_path, "r", "3")
    agent = configured()
    state = StateFile(path)
    state.save(agent.snapshot())                       # seq 1 -> slot 1
    agent.handle(p.FreeLength(run="r", step=1, task="t", edge="3", s=1.25))
    state.save(agent.snapshot())                       # seq 2 -> slot 0
    state.close()
    with open(path, "r+b") as fh:                      # a write torn halfway through slot 0
        fh.seek(40)
        fh.write(b"\xff" * 64)
    restored = load_agent("r", "3", StateFile(path))
    assert restored.memory is None and restored.L == 1.0  # the snapshot before the torn one
    assert os.path.getsize(path) <= 2 * SLOT_BYTES


def test_state_file_resumes_the_pending_free_length(tmp_path):
    path = state_path(tmp_path, "r", "3")
    agent = configured()
    agent.handle(p.FreeLength(run="r", step=1, task="t", edge="3", s=1.25))
    StateFile(path).save(agent.snapshot())
    restored = load_agent("r", "3", StateFile(path))
    reply = restored.handle(p.ClampedLength(run="r", step=1, task="t", edge="3", s=1.45))
    assert isinstance(reply, p.Actuated) and reply.L == pytest.approx(1.0 + 0.5 * (1.45 - 1.25), abs=1e-15)


def test_a_state_file_of_another_run_or_edge_is_refused(tmp_path):
    path = state_path(tmp_path, "r", "3")
    StateFile(path).save(configured(run="other").snapshot())
    with pytest.raises(AgentStateError, match="other"):
        load_agent("r", "3", StateFile(path))


@pytest.mark.parametrize("argv", [["edge_agent", "--edge", "a/b", "--run", "r"],
                                  ["edge_agent", "--edge", "1", "--run", "bad run"],
                                  ["physics_server", "--scene", "symmetry-sim", "--run", "x*"],
                                  ["supervisor", "symmetry-sim", "--run", "a/b"]])
def test_a_bad_id_is_named_before_any_connection(argv):
    out = subprocess.run([sys.executable, "-m", *argv, "--connect", "tcp/127.0.0.1:1"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "is not 1-64 characters" in out.stderr
