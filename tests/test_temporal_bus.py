"""The temporal rule over Zenoh (supervisor/runtime/temporal_bus.py, PROTOCOL.md section 18)
against its in-process run (supervisor/runtime/temporal.py), the independent truth: the same
L to the last bit, per process and batched, on a secured router; an observer sees samples and
never a `free` or `clamped`; an agent SIGKILLed mid-period resumes from its state file; a lost
sample is integrated over as in process, and what it costs is measured (docs/TEMPORAL.md)."""
from __future__ import annotations

import math
import threading

import numpy as np
import pytest
import zenoh

from edge_agent import protocol as p
from edge_agent.bus.zenoh_config import zenoh_config
from physics_server.measure import Physics
from physics_server.scenes import load_scene
from supervisor.runtime.temporal import InprocEdges, TemporalConfig, TemporalTeacher, train_temporal


class Observer:
    """Every put of a run, by kind (a packed batch or a batch counted by its items' kinds)."""

    def __init__(self, config: zenoh.Config, run: str) -> None:
        self.run, self.kinds, self.lock = run, {}, threading.Lock()
        self.session = zenoh.open(config)
        self.session.declare_subscriber(f"clnet/{run}/**", zenoh.handlers.Callback(self._on, indirect=False))

    def _on(self, sample) -> None:
        msg = p.decode(sample.payload.to_bytes(), run=self.run, max_bytes=p.MAX_BULK_BYTES)
        counts = [(part.kind, part.n) for part in msg.parts] if msg.KIND == "packed" else \
            [(m.KIND, 1) for m in p.unpack_replies(msg)]
        with self.lock:
            for kind, n in counts:
                self.kinds[kind] = self.kinds.get(kind, 0) + n

    def close(self) -> None:
        self.session.close()


def _reference(scene_name: str, **options) -> tuple[list, int]:
    scene = load_scene(scene_name, seed=options.pop("seed"), size=options.pop("size", None))
    result = train_temporal(scene, TemporalConfig.from_scene(scene, **options))
    return result.L, len(result.periods)


def _secured_run(clnet_run, scene: str, per_process: int, **train):
    """A secured run whose agents start after an observer listens (it sees the configure round too)."""
    run = clnet_run(scene, per_process=per_process, start_agents=False, secure=True, rule="temporal", **train)
    observer = Observer(run.zenoh_config(), run.run)
    run.stack.start_agents([e for e in run.edges], per_process)
    return run, observer


@pytest.mark.parametrize("scene, per_process, train, reference", [
    ("symmetry-sim", 1, dict(seed=1, error_threshold=1e-3), dict(seed=1, error_threshold=1e-3)),
    ("random", 608, dict(seed=0, size=1200, steps=3), dict(seed=0, size=1200, max_periods=3)),
], ids=["per-process", "batched"])
def test_a_secured_bus_run_learns_the_in_process_L_to_the_bit_and_no_phase_is_sent(
        clnet_run, scene, per_process, train, reference):
    run, observer = _secured_run(clnet_run, scene, per_process, **train)
    try:
        result = run.wait(timeout=300)
    finally:
        observer.close()
    assert result.returncode == 0, run.stack.log("supervisor")
    L, periods = _reference(scene, **reference)
    assert result.summary["rule"] == "temporal" and result.summary["periods"] == periods
    assert result.summary["L"] == L   # every float equal: to the last bit
    if scene == "symmetry-sim":
        assert result.summary["error"] <= 1e-3 and result.summary["halted"] == "error-threshold"
    edges, ticks = len(run.edges), periods * result.summary["params"]["ticks"]
    seen = observer.kinds
    assert "free" not in seen and "clamped" not in seen, seen
    assert seen["sample"] == seen["sampled"] == edges * ticks, seen   # each sample once, each answered once
    assert seen["configure"] == edges
    bus = result.summary["bus"]
    assert bus["samples_delivered"] == edges * ticks


@pytest.fixture
def session(clnet_router):
    with zenoh.open(zenoh_config(connect=[clnet_router])) as s:
        yield s


def test_an_agent_sigkilled_mid_period_resumes_its_memory_and_the_run_ends_at_the_uninterrupted_L(
        clnet_run, session):
    run = clnet_run("symmetry-sim", rule="temporal", seed=1, error_threshold=1e-3)
    replied, gone = threading.Event(), threading.Event()

    def on_reply(sample) -> None:   # edge 2 has taken tick 11: period 1, index 3 (the slow ramp)
        msg = p.decode(sample.payload.to_bytes(), run=run.run)
        if isinstance(msg, p.Sampled) and msg.tick == 11:
            replied.set()
    keep = [session.declare_subscriber(p.reply_key(run.run, "2"), on_reply),
            session.liveliness().declare_subscriber(
                p.agent_token(run.run, "2"), lambda s: gone.set() if s.kind == zenoh.SampleKind.DELETE else None)]
    assert replied.wait(60)
    run.stack.kill("agent-2")
    assert gone.wait(10)
    run.stack.start_agent(["2"])
    result = run.wait(timeout=300)
    del keep
    assert result.returncode == 0, run.stack.log("supervisor")
    L, periods = _reference("symmetry-sim", seed=1, error_threshold=1e-3)
    assert result.summary["periods"] == periods > 2   # the kill came mid-run, in period 1
    assert result.summary["L"] == L


class DroppingTicks(InprocEdges):
    """The in-process edges with the test hook's losses: those agents' samples never reach
    their memory; they hold their L (as the bus node's hook does, edge_agent/bus/node.py)."""

    def __init__(self, physics: Physics, lost: set) -> None:
        super().__init__(physics)
        self.lost = lost

    def samples(self, tick: int, state) -> np.ndarray:
        s = state.s_measured[self.port.tunable]
        out = np.array([agent.L if (str(agent.edge), tick) in self.lost else agent.sample(tick, v)
                        for agent, v in zip(self.agents, s.tolist())])
        self.port.set_tunable_L(dict(zip(self.tunable, out.tolist())))
        return out


# period 1 of 8 ticks: tick 9 its clamped end (the jump the memory learns from), tick 10 the
# first sample of the slow ramp after it (the memory's decay is then read across the gap)
LOSSES = {"clamped end": {("2", 9)}, "after the jump": {("2", 10)}}


@pytest.mark.parametrize("where", sorted(LOSSES))
def test_a_lost_sample_is_integrated_over_on_the_bus_as_in_process_and_its_cost_is_small(
        clnet_run, monkeypatch, where):
    lost = LOSSES[where]
    monkeypatch.setenv("CLNET_TEST_DROP_SAMPLES", ",".join(f"{e}:{t}" for e, t in lost))
    run = clnet_run("symmetry-sim", rule="temporal", seed=1, steps=10)
    result = run.wait(timeout=300)
    assert result.returncode == 0, run.stack.log("supervisor")
    assert "lost (test hook" in run.stack.log("agent-2")
    scene = load_scene("symmetry-sim", seed=1)
    cfg = TemporalConfig.from_scene(scene, max_periods=10)
    physics = Physics(scene)
    L0 = physics.tunable_L.copy()
    with_loss = TemporalTeacher(physics, scene.tasks(cfg.task_set), cfg, DroppingTicks(physics, lost)).run()
    assert result.summary["L"] == with_loss.L   # the bus agent integrated over the gap as in process
    full = np.array(train_temporal(scene, cfg).L)
    motion = np.abs(full - L0).max()
    cost = float(np.abs(np.array(with_loss.L) - full).max() / motion)
    print(f"lost sample on the {where}: |L - L_uninterrupted| max / motion max = {cost:.3g}")
    assert 0 < cost < (0.05 if where == "clamped end" else 1e-5)   # measured: 5.1e-3 and 4.0e-7
    assert math.isfinite(result.summary["error"])


def test_a_bank_sigkilled_mid_period_resumes_from_its_state_file_and_the_run_ends_at_the_uninterrupted_L(
        clnet_run):
    run = clnet_run("random", per_process=608, secure=True, rule="temporal", seed=0, size=1200, steps=3)
    from supervisor.runtime.launcher import agent_name, chunks
    first = chunks(run.edges, 608)[0]   # the first bank's edges (ids in string order)
    name = agent_name(first)
    taken = threading.Event()

    def on_reply(sample) -> None:   # the first bank has answered tick 11: period 1, index 3
        msg = p.decode(sample.payload.to_bytes(), run=run.run, max_bytes=p.MAX_BULK_BYTES)
        if msg.KIND == "packed" and any(part.kind == "sampled" and part.column("tick")[0] == 11 and
                                        first[0] in part.edges for part in msg.parts):
            taken.set()
    with zenoh.open(run.zenoh_config()) as watcher:
        watcher.declare_subscriber(f"clnet/{run.run}/group/*/reply", on_reply)
        assert taken.wait(120)
        run.stack.kill(name)
        run.stack.log_level = "INFO"   # the restarted bank says where it resumed from
        run.stack.start_agent(first)
        result = run.wait(timeout=300)
    assert result.returncode == 0, run.stack.log("supervisor")
    assert "resumed from" in run.stack.log(name)   # the bank's own file, not a fresh bank
    L, periods = _reference("random", seed=0, size=1200, max_periods=3)
    assert result.summary["periods"] == periods
    assert result.summary["L"] == L
