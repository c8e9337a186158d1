"""Over the bus the learned k (and L) equal the in-process run's to the last bit, for edges
that learn k and edges that learn both, one agent per process and two per process (issue 13).
A group hosted as one agent bank learns k too (tests/test_bank_stiffness.py: bit for bit)."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import zenoh

from edge_agent.bus.zenoh_config import zenoh_config
from supervisor.pytest_plugin import inproc_summary


@pytest.fixture
def session(clnet_router):
    with zenoh.open(zenoh_config(connect=[clnet_router])) as s:
        yield s

CASES = [("symmetry-sim", dict(seed=1, steps=6, learn="k", alpha_k=5.0, no_quantize=True), 1),
         ("symmetry-sim", dict(seed=2, steps=6, learn="both", alpha_k=5.0, no_quantize=True), 1),
         # two agents in one process, as batches to EdgeAgents (a chosen actuator: no bank)
         ("motion-divider", dict(task="relative", steps=12, learn="k", alpha_k=1.0, no_quantize=True), 2),
         # a hundred agents in one process: an agent bank (no actuator chosen)
         ("random-3d", dict(size=200, seed=0, steps=4, learn="both", alpha_k=8.0, no_quantize=True), 100)]


def test_bus_runs_learn_the_same_k_and_L_as_in_process(clnet_run):
    runs = [(scene, opts, clnet_run(scene, per_process=per, actuator="simulated" if per == 2 else None, **opts))
            for scene, opts, per in CASES]
    for scene, opts, run in runs:
        result = run.wait()
        ref = inproc_summary(scene, **opts)
        assert ref["steps"] > 0 and ref["k_final"] != ref["k_initial"], ref["halt_message"]
        assert result.summary is not None, result.stdout
        assert result.returncode == 0, result.stdout
        assert (result.summary["halted"], result.summary["steps"]) == (ref["halted"], ref["steps"])
        assert result.summary["k_final"] == ref["k_final"]  # to the bit
        assert result.summary["L_final"] == ref["L_final"]
        assert np.all(np.isfinite(result.summary["k_final"]))


def test_an_agent_bank_learns_k_as_the_agent_does():
    from edge_agent.core.agent import EdgeAgent
    from edge_agent.bank.arrays import AgentBank
    from edge_agent.protocol import ClampedLength, Configure, FreeLength
    bank, agent = AgentBank("r", ["0", "1"]), EdgeAgent("r", "0")
    for msg in (Configure(run="r", step=0, edge="0", alpha=0.5, L=1.0, L_min=0.0, L_max=2.0, quantum=0.0,
                          id="", dof="k", l=0.5, k=1.0, k_min=0.5, k_max=2.0, k_quantum=0.0, alpha_k=1.0),
                FreeLength(run="r", step=1, task="t", edge="0", s=1.7),
                ClampedLength(run="r", step=1, task="t", edge="0", s=1.9)):
        assert bank.handle(msg) == agent.handle(msg)
    journal_aside = {key: v for key, v in agent.snapshot().items() if key != "move"}  # a bank's journal is the batch
    assert bank.stiffness(0) == agent.k != 1.0 and bank.snapshot(0) == journal_aside


def _whole_rows(out) -> int:
    """The record's rows so far, each a whole line: none before the supervisor has made
    ``steps.jsonl`` (its directory comes first), a line still being written not counted."""
    try:
        return (out / "steps.jsonl").read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def test_a_killed_supervisor_of_a_k_run_is_resumed_to_the_same_k_and_L(clnet_router, tmp_path):
    import json
    import subprocess
    import time

    from physics_server.scenes import load_scene
    from supervisor.runtime.launcher import Stack
    opts = ["random", "--size", "150", "--seed", "1", "--steps", "20", "--learn", "both", "--alpha-k", "2",
            "--no-alignment"]
    out = tmp_path / "record"
    with Stack("resume-k", tmp_path) as stack:
        stack.endpoint = clnet_router
        stack.start_physics("random", size=150, seed=1, learn="both")
        ids = [str(int(e)) for e in load_scene("random", size=150, seed=1).tunable]
        stack.start_agents(ids, per_process=len(ids) // 2 + 1, extra=["--actuator", "simulated"])  # EdgeAgents
        stack.start_supervisor([*opts, "--out", str(out)], stdout=subprocess.PIPE)
        deadline = time.monotonic() + 120
        while _whole_rows(out) < 3:
            assert time.monotonic() < deadline and stack.procs["supervisor"].poll() is None, stack.log("supervisor")
            time.sleep(0.05)
        stack.kill("supervisor")
        kept = _whole_rows(out)  # a row torn by the kill is not kept: the resume cuts it and redoes its step
        again = stack.start_supervisor([*opts, "--out", str(out), "--resume", "--json"], stdout=subprocess.PIPE)
        said, _ = again.communicate(timeout=300)
        assert again.returncode == 0, stack.log("supervisor")
    summary = json.loads(said.decode().strip().splitlines()[-1])
    reference = inproc_summary("random", size=150, seed=1, steps=20, learn="both", alpha_k=2.0, no_alignment=True)
    assert summary["steps"] == reference["steps"] > kept and summary["halted"] == reference["halted"]
    assert summary["k_final"] == reference["k_final"] and summary["L_final"] == reference["L_final"]


def test_a_stiffness_plugin_over_the_bus_survives_an_agent_restart_to_the_same_k(clnet_run, session):
    """The agents' stiffness plug-in (noisy simulated springs, seeded per edge) over the bus,
    one agent SIGKILLed mid-step and started again without the option: it takes the plug-in
    from its state file, and the run ends at the in-process k to the bit."""
    from edge_agent import protocol as p
    from edge_agent.actuators.plugins import ActuatorChoice
    from physics_server.scenes import load_scene
    from supervisor.cli import cmd_train
    from supervisor.runtime.inproc import TrainConfig, run_configs
    plugin = ["--stiffness-actuator", "simulated-stiffness", "--stiffness-actuator-option", "noise=0.002",
              "--stiffness-actuator-option", "seed=3"]
    opts = dict(seed=1, steps=8, learn="k", alpha_k=5.0, no_quantize=True)
    run = clnet_run("symmetry-sim", agent_extra=plugin, **opts)
    pending, gone = threading.Event(), threading.Event()
    subs = [session.declare_subscriber(p.state_key(run.run, "2"), lambda s: pending.set() if p.decode(
                s.payload.to_bytes()).pending_step == 3 else None),
            session.liveliness().declare_subscriber(p.agent_token(run.run, "2"), lambda s: gone.set()
                                                    if s.kind == zenoh.SampleKind.DELETE else None)]
    assert pending.wait(60)
    run.stack.kill("agent-2")
    assert gone.wait(10)
    run.stack.start_agent(["2"])  # no stiffness option: the state file names the plug-in
    result = run.wait()
    for sub in subs:
        sub.undeclare()
    scene = load_scene("symmetry-sim", seed=1).with_learning("k")
    config = TrainConfig.from_scene(scene, quantize=False, max_steps=8, alpha_k=5.0, seed=1)
    ref = cmd_train.summarise(scene.name, run_configs(scene, [config], stiffness=ActuatorChoice(
        "simulated-stiffness", {"noise": "0.002", "seed": "3"})), False)
    assert result.returncode == 0, run.stack.log("supervisor")
    assert result.summary["k_final"] == ref["k_final"] and result.summary["L_final"] == ref["L_final"]
    plain = inproc_summary("symmetry-sim", **opts)
    assert plain["k_final"] != ref["k_final"]  # the plug-in's noise did reach the springs
