"""Above a size the in-process agents are one AgentBank: the same learned L, the same step
records, bit for bit, as one EdgeAgent per edge (forced both ways on the same runs)."""
import numpy as np
import pytest

from physics_server.scenes import load_scene
from supervisor.runtime import bank_port
from supervisor.runtime.bank_port import BankTransport
from supervisor.runtime.inproc import InProcTransport, TrainConfig, build


def run(scene, cfg, min_edges, monkeypatch):
    monkeypatch.setattr(bank_port, "BANK_MIN_EDGES", min_edges)
    trainer = build(scene, cfg)
    return trainer, trainer.run()


@pytest.mark.parametrize("name,overrides", [
    ("symmetry", dict(max_steps=12)),                     # quantised, lab units
    ("nonlinear-39", dict(max_steps=8)),                  # range ends off the quantum grid
    ("random", dict(max_steps=6, alpha=8.0, diagnostics=False)),  # saturating updates
])
def test_bank_and_per_edge_agents_learn_the_same_to_the_bit(name, overrides, monkeypatch):
    scene = load_scene(name, size=300 if name == "random" else None, seed=1)
    cfg = TrainConfig.from_scene(scene, **overrides)
    t_bank, bank = run(scene, cfg, 1, monkeypatch)
    t_edge, edge = run(scene, cfg, 10**9, monkeypatch)
    assert isinstance(t_bank.transport, BankTransport) and isinstance(t_edge.transport, InProcTransport)
    assert bank.failure is None and edge.failure is None
    assert bank.halted == edge.halted and len(bank.steps) == len(edge.steps) > 0
    assert np.array_equal(bank.L_final, edge.L_final)
    for a, b in zip(bank.steps, edge.steps):
        da, db = a.as_dict(), b.as_dict()
        for key in ("L", "L_before", "dL_requested", "dL_done", "saturated", "error", "contrast"):
            assert da[key] == db[key], (key, a.step)


def test_a_bank_refusal_fails_the_run_like_a_per_edge_one(monkeypatch):
    scene = load_scene("symmetry-sim", seed=1)
    L = scene.network.L.copy()
    L[2] = 0.2  # below the turnbuckle's range: the agent refuses its configure
    cfg = TrainConfig.from_scene(scene, max_steps=3)
    for min_edges in (1, 10**9):
        monkeypatch.setattr(bank_port, "BANK_MIN_EDGES", min_edges)
        result = build(scene, cfg, L=L).run()
        assert result.halted == "failed" and "bad_value" in result.failure and "edge 2" in result.failure


@pytest.mark.parametrize("name,size,learn,overrides", [
    ("random", 1500, "both", dict(max_steps=5, alpha_k=2.0)),    # ~2,000 edges, L and k
    ("random", 300, "k", dict(max_steps=5, alpha_k=2.0, diagnostics=False)),
    ("symmetry", None, "both", dict(max_steps=8, alpha_k=1.0)),  # quantised, lab units
])
def test_a_k_run_through_the_bank_learns_the_same_k_and_L_to_the_bit(name, size, learn, overrides, monkeypatch):
    scene = load_scene(name, size=size, seed=1).with_learning(learn)
    cfg = TrainConfig.from_scene(scene, **overrides)
    t_bank, bank = run(scene, cfg, 1, monkeypatch)
    t_edge, edge = run(scene, cfg, 10**9, monkeypatch)
    assert isinstance(t_bank.transport, BankTransport) and isinstance(t_edge.transport, InProcTransport)
    assert bank.failure is None and edge.failure is None, (bank.failure, edge.failure)
    assert bank.halted == edge.halted and len(bank.steps) == len(edge.steps) > 0
    assert bank.k_final == edge.k_final and bank.k_final != bank.k_initial
    assert bank.L_final == edge.L_final
    for a, b in zip(bank.steps, edge.steps):
        da, db = a.as_dict(), b.as_dict()
        for key in ("L", "L_before", "dL_requested", "dL_done", "saturated", "error", "contrast", "k", "k_before",
                    "dk_requested", "dk_done"):
            assert da[key] == db[key], (key, a.step)
