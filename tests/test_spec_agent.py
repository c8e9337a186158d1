"""PROTOCOL.md is enough to write an agent: tests/spec_agent/ was written from it alone (stdlib,
msgpack, zenoh; nothing of edge_agent/), and secured bus runs served by it, alone or beside the
reference agents, learn the in-process L (and k) to the bit."""
from __future__ import annotations

import os
import threading
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

from supervisor.pytest_plugin import inproc_summary

TESTS = Path(__file__).resolve().parent


@pytest.fixture
def spec_agents():
    """start(run, edges) spawns one spec agent a given edge with its own credentials; every one is
    stopped by its pid at teardown."""
    procs: list[subprocess.Popen] = []

    def start(run, edges, state_dir="spec-state", extra=()):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
        for edge in edges:
            argv = [sys.executable, "-m", "spec_agent.agent", "--run", run.run, "--edge", edge,
                    "--config", run.config_file(f"agent-{edge}"),
                    "--state-dir", str(run.stack.work_dir / state_dir), *extra]
            procs.append(subprocess.Popen(argv, env=env, cwd=str(run.stack.work_dir),
                                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
        return procs[-len(edges):]

    try:
        yield start
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=10)


def _check(run, mine, ref, keys=("L_final",)):
    result = run.wait()
    assert ref["steps"] > 0, ref["halt_message"]  # a reference that trained
    assert result.returncode == 0, run.stack.log("supervisor")
    for proc in mine:  # every spec agent exits 0 on the run's halt
        assert proc.wait(timeout=30) == 0, proc.stderr.read().decode(errors="replace")
    assert (result.summary["halted"], result.summary["steps"]) == (ref["halted"], ref["steps"])
    for key in keys:
        assert result.summary[key] == ref[key]  # to the bit


def test_spec_agents_alone_learn_the_in_process_L_and_keep_its_halt(clnet_run, spec_agents):
    """... and the halt is latched (section 4, schema 7): a spec agent started again into the
    run drives nothing and exits 4 when no unhalt comes; given one, after answering the kept
    halt on its `halted` key (read by the reference decoder with the supervisor's credentials),
    it clears its file, serves (its token is up) and keeps the next halt again."""
    import zenoh

    from edge_agent import protocol as p
    opts = dict(seed=1, steps=8)
    run = clnet_run("symmetry-sim", own_edges=["0", "1", "2", "3", "4"], secure=True, **opts)
    mine = spec_agents(run, run.own_edges)
    _check(run, mine, inproc_summary("symmetry-sim", **opts))
    (last,) = spec_agents(run, ["0"], extra=["--grace", "0.5"])
    assert last.wait(timeout=30) == 4
    assert "halted: " in last.stderr.read().decode(errors="replace")
    (again,) = spec_agents(run, ["0"], extra=["--grace", "60"])
    said = again.stderr.readline().decode(errors="replace")  # before it serves its halted key
    assert said.startswith("spec_agent: halted: ") and "(by the supervisor, step 8)" in said, said
    kept = run.stack.work_dir / "spec-state" / run.run / "halted"
    with zenoh.open(zenoh.Config.from_file(run.config_file("supervisor"))) as boss:
        halts = []
        for _ in range(50):  # its queryable follows the line at once; a get with none returns at once
            halts = [p.decode(r.ok.payload.to_bytes(), run=run.run) for r in
                     boss.get(f"clnet/{run.run}/edge/0/halted", timeout=2.0) if r.ok is not None]
            if halts or threading.Event().wait(0.1):
                break
        assert [(h.KIND, h.step, h.by) for h in halts] == [("halt", 8, "the supervisor")]
        boss.put(p.control_key(run.run), p.Unhalt(run=run.run, step=0, reason="test", by="t").to_wire())
        token = []
        for _ in range(100):  # the resumed agent clears its file, then declares its token
            token = [r for r in boss.liveliness().get(p.agent_token(run.run, "0"), timeout=2.0) if r.ok is not None]
            if token or threading.Event().wait(0.1):
                break
        assert token and not kept.exists()
        boss.put(p.control_key(run.run), p.Halt(run=run.run, step=8, reason="again", by="t").to_wire())
        assert again.wait(timeout=30) == 0 and kept.exists()


def test_spec_agents_learn_k_to_the_bit(clnet_run, spec_agents):
    opts = dict(seed=1, steps=6, learn="k", alpha_k=5.0, no_quantize=True)
    run = clnet_run("symmetry-sim", own_edges=["0", "1", "2", "3", "4"], secure=True, **opts)
    mine = spec_agents(run, run.own_edges)
    ref = inproc_summary("symmetry-sim", **opts)
    assert ref["k_final"] != ref["k_initial"]  # k was learned, or the test proves nothing
    _check(run, mine, ref, keys=("L_final", "k_final"))


def test_spec_agents_beside_reference_agents_learn_the_in_process_L(clnet_run, spec_agents):
    opts = dict(seed=2, steps=8)
    run = clnet_run("symmetry-sim", own_edges=["0", "2", "4"], secure=True, **opts)
    mine = spec_agents(run, run.own_edges)
    _check(run, mine, inproc_summary("symmetry-sim", **opts))


def test_a_killed_spec_agent_resumes_from_its_state_file(clnet_run, spec_agents):
    """SIGKILLed while it holds step 3's free length, the spec agent of edge 2 comes back from
    its state file (section 8) and the run still ends at the in-process L to the bit. A spec
    agent started while it is down for edge 0, which a reference agent holds, refuses to start
    (exit status 3, sections 8 and 13)."""
    import zenoh
    opts = dict(seed=2, steps=8)
    run = clnet_run("symmetry-sim", own_edges=["2"], secure=True, **opts)
    pending = threading.Event()

    def on_state(sample):
        if msgpack.unpackb(sample.payload.to_bytes()).get("pending_step") == 3:
            pending.set()
    with zenoh.open(run.zenoh_config()) as watcher:
        watcher.declare_subscriber(f"clnet/{run.run}/edge/2/state", on_state)
        (first,) = spec_agents(run, ["2"])
        assert pending.wait(timeout=90), "edge 2 never held step 3's free length"
        first.kill()
        assert first.wait(timeout=10) == -9
        (intruder,) = spec_agents(run, ["0"])  # the run waits for edge 2 meanwhile: edge 0 stays held
        assert intruder.wait(timeout=60) == 3, intruder.stderr.read().decode(errors="replace")
        (second,) = spec_agents(run, ["2"])
        _check(run, [second], inproc_summary("symmetry-sim", **opts))


def test_a_spec_agent_beside_groups_declared_by_group(clnet_run, spec_agents):
    """Section 17: reference agents two a process, declared by group (no per-edge tokens).
    A spec agent for edge 1, which a live group's roster lists, refuses to start (exit 3);
    the spec agent of edge 4 then completes the run to the in-process L."""
    import zenoh

    from edge_agent import protocol as p
    opts = dict(seed=3, steps=6)
    run = clnet_run("symmetry-sim", own_edges=["4"], per_process=2, secure=True,
                    agent_extra=["--declare", "group"], **opts)
    with zenoh.open(run.zenoh_config()) as watcher:
        listed = []
        for _ in range(300):  # until the group of edges 0 and 1 is up and says so
            groups = [str(r.ok.key_expr).rsplit("/", 1)[-1] for r in
                      watcher.liveliness().get(f"clnet/{run.run}/groups/*", timeout=2.0) if r.ok is not None]
            listed = [e for g in groups for r in watcher.get(f"clnet/{run.run}/group/{g}/members", timeout=2.0)
                      if r.ok is not None for e in p.decode(r.ok.payload.to_bytes(), run=run.run).edges]
            if "1" in listed or threading.Event().wait(0.1):
                break
    assert "1" in listed
    env = dict(os.environ, PYTHONPATH=str(TESTS))
    intruder = subprocess.run([sys.executable, "-m", "spec_agent.agent", "--run", run.run, "--edge", "1",
                               "--config", run.config_file("agent-4"),
                               "--state-dir", str(run.stack.work_dir / "intruder")],
                              env=env, capture_output=True, timeout=60)
    assert intruder.returncode == 3, intruder.stderr.decode(errors="replace")
    mine = spec_agents(run, ["4"])
    _check(run, mine, inproc_summary("symmetry-sim", **opts))
