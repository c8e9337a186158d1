"""The in-process learning loop: the agents' rule against an independent physics
computation, protocol objects on the transport, quantisation, failures reported."""
import numpy as np
import pytest

from edge_agent.protocol import ClampedLength, Configure, FreeLength, Refused
from physics_server.measure import Physics
from physics_server.scenes import load_scene
from supervisor.runtime.inproc import (InProcTransport, TrainConfig, Trainer, build, make_agents, run_configs,
                               train)


class Recording:
    """A transport that records every message and reply going through it."""

    def __init__(self, inner, tamper=None):
        self.inner, self.tamper, self.log = inner, tamper, []

    def exchange(self, messages):
        if self.tamper is not None:
            messages = [self.tamper(m) for m in messages]
        replies = self.inner.exchange(messages)
        self.log.append((list(messages), replies))
        return replies


def md_scene():
    return load_scene("motion-divider")


def test_agents_apply_the_rule_the_physics_predicts():
    scene = load_scene("symmetry-sim")
    cfg = TrainConfig.from_scene(scene, alpha=0.4, max_steps=3)
    L0 = scene.network.L.copy()
    L0[:5] = [0.6, 0.9, 0.7, 0.55, 0.95]
    result = train(scene, cfg, L=L0)
    # replay step 1 with a separate Physics: dL = alpha (s_C - s_F) on every tunable edge
    ref = Physics(scene, L=L0, ftol=1e-12)
    task = scene.tasks()[0]
    free = ref.relax_free(task)
    signal = ref.learning_signal(free, ref.relax_clamped(task, free, 1.0))
    np.testing.assert_allclose(result.steps[0].dL_requested, 0.4 * signal, atol=1e-9)
    np.testing.assert_allclose(result.steps[0].dL_done, 0.4 * signal, atol=1e-9)  # continuous
    np.testing.assert_allclose(result.steps[0].L, L0[:5] + 0.4 * signal, atol=1e-9)


def test_transport_carries_protocol_messages_and_physics_follows_agents():
    scene = md_scene()
    cfg = TrainConfig.from_scene(scene, max_steps=4, error_threshold=1e-12)
    trainer = build(scene, cfg)
    rec = Recording(trainer.transport)
    trainer.transport = rec
    result = trainer.run()
    kinds = [type(msgs[0]) for msgs, _ in rec.log]
    assert kinds == [Configure] + [FreeLength, ClampedLength] * 4
    for msgs, replies in rec.log:
        assert sorted(m.edge for m in msgs) == ["0", "1"]
        assert [r.edge for r in replies] == [m.edge for m in msgs]
        assert not any(isinstance(r, Refused) for r in replies)
    agents = rec.inner.agents
    assert [agents[str(e)].L for e in scene.tunable] == result.L_final
    np.testing.assert_array_equal(trainer.physics.tunable_L, result.L_final)
    assert [s.step for s in result.steps] == [1, 2, 3, 4]


def test_quantised_updates_are_whole_half_turns():
    scene = md_scene()
    q = scene.defaults["quantum"]
    result = train(scene, TrainConfig.from_scene(scene, max_steps=6, error_threshold=1e-12))
    assert result.config.quantum == q
    L0 = np.array(result.L_initial)
    for step in result.steps:
        turns = (np.array(step.L) - L0) / q
        np.testing.assert_allclose(turns, np.round(turns), atol=1e-9)
    cont = train(scene, TrainConfig.from_scene(scene, quantize=False, max_steps=6, error_threshold=1e-12))
    assert cont.config.quantum == 0.0
    turns = (np.array(cont.steps[0].L) - L0) / q
    assert np.max(np.abs(turns - np.round(turns))) > 1e-3


def test_turnbuckle_coarser_than_the_update_stalls_and_halts():
    scene = md_scene()
    # an update of alpha*e = 0.16 * 2 = 0.32 cm; a 1 cm quantum rounds it to nothing
    cfg = TrainConfig.from_scene(scene, quantum=1.0, max_steps=20, error_threshold=1e-6)
    result = train(scene, cfg)
    assert result.halted == "updates-zero" and len(result.steps) == 2
    assert result.final.errors == result.initial.errors


def test_refused_message_fails_the_run_naming_the_edge():
    scene = md_scene()
    trainer = build(scene, TrainConfig.from_scene(scene, max_steps=5))

    def tamper(m):  # the clamped length of edge 1 arrives for another task
        if isinstance(m, ClampedLength) and m.edge == "1":
            return ClampedLength(run=m.run, step=m.step, task="other", edge=m.edge, s=m.s)
        return m

    trainer.transport = Recording(trainer.transport, tamper)
    result = trainer.run()
    assert result.halted == "failed"
    assert "edge 1" in result.failure and "no_free_length" in result.failure
    assert trainer.machine.phase.value == "HALTED"
    assert result.steps == []


def test_failed_relaxation_fails_the_run():
    scene = load_scene("symmetry-sim", seed=0)  # detuned: the reference positions are not at rest
    cfg = TrainConfig.from_scene(scene, max_steps=5, calibrate=False)
    trainer = build(scene, cfg)
    trainer.physics.solver, trainer.physics.solver_options = "newton", {"maxiter": 0}
    result = trainer.run()
    assert result.halted == "failed" and "did not relax" in result.failure


def test_trials_keep_L_and_step_numbers():
    scene = md_scene()
    trials = scene.defaults["trials"][:2]
    configs = [TrainConfig.from_scene(scene, alpha=t["alpha"], task_set=t["task_set"], max_steps=5,
                                      error_threshold=1e-12) for t in trials]
    first, second = run_configs(scene, configs)
    assert second.L_initial == first.L_final
    assert second.steps[0].step == first.steps[-1].step + 1
    assert second.config.alpha == trials[1]["alpha"]


def test_noise_is_reproducible_with_its_seed():
    scene = md_scene()
    runs = [train(scene, TrainConfig.from_scene(scene, noise=0.1, seed=s, max_steps=8)).L_final
            for s in (5, 5, 6)]
    assert runs[0] == runs[1] and runs[0] != runs[2]


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="alpha"):
        TrainConfig(alpha=-1.0)
    with pytest.raises(ValueError, match="eta"):
        TrainConfig(alpha=0.4, eta=1.5)
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(alpha=0.4, max_steps=0)
    with pytest.raises(ValueError, match="noise"):
        TrainConfig(alpha=0.4, noise=float("nan"))


def test_trainer_reuses_any_transport():
    # the loop only needs exchange(messages) -> replies: a transport built elsewhere works
    scene = md_scene()
    phys = Physics(scene)
    transport = InProcTransport(make_agents("other-run", phys.tunable))
    cfg = TrainConfig.from_scene(scene, max_steps=3, run="other-run")
    result = Trainer(phys, transport, scene.tasks(), cfg).run()
    assert len(result.steps) == 3 and result.failure is None


def test_replies_out_of_step_fail_the_run_through_the_phase_machine():
    # a transport that hands back replies labelled with a stale step: the barrier refuses them
    from dataclasses import replace as dc_replace

    scene = md_scene()
    trainer = build(scene, TrainConfig.from_scene(scene, max_steps=5))
    inner = trainer.transport

    class Stale:
        def exchange(self, messages):
            replies = inner.exchange(messages)
            if isinstance(messages[0], FreeLength) and messages[0].step == 2:
                replies = [dc_replace(r, step=1) for r in replies]
            return replies

    trainer.transport = Stale()
    result = trainer.run()
    assert result.halted == "failed" and "stale" in result.failure
    assert len(result.steps) == 1


def test_messages_survive_the_wire_unchanged():
    # every message and reply through msgpack bytes and back: the same learned L, bit for bit
    from edge_agent.protocol import decode

    class Wire:
        def __init__(self, inner):
            self.inner = inner

        def exchange(self, messages):
            sent = [decode(m.to_wire()) for m in messages]
            return [decode(r.to_wire()) for r in self.inner.exchange(sent)]

    scene = load_scene("symmetry-sim", seed=4)
    cfg = TrainConfig.from_scene(scene, max_steps=8, noise=1e-3, seed=4)
    direct = train(scene, cfg)
    trainer = build(scene, cfg)
    trainer.transport = Wire(trainer.transport)
    wired = trainer.run()
    assert wired.L_final == direct.L_final and len(wired.steps) == len(direct.steps) == 8


def test_the_alignment_computed_with_the_clamped_relax_is_that_of_the_agents_update():
    """The diagnostic rides on the clamped relax (no round trip of its own over the bus): it
    must equal the cosine of the update the agents actually asked for, to the bit."""
    scene = load_scene("nonlinear-39", seed=3)
    cfg = TrainConfig.from_scene(scene, max_steps=2, calibrate=False)
    result = train(scene, cfg)
    ref = Physics(scene, ftol=cfg.ftol)
    task = scene.tasks(cfg.task_set)[0]
    free = ref.relax_free(task)
    asked = np.array(result.steps[0].dL_requested)  # from the agents' replies
    assert result.steps[0].alignment == ref.alignment(task, free, asked)
