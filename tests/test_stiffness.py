"""Stiffness as a learning degree of freedom (issue 13), each against an independent truth:
finite differences of the contrast and of the cost, the paper's closed form for relative
tasks on the motion divider, the nudged tension itself, and the other degree of freedom."""
from __future__ import annotations

import json

import numpy as np
import pytest

from edge_agent.core.agent import EdgeAgent
from edge_agent.protocol import Actuated, ClampedLength, Configure, Configured, FreeLength, Refused, from_map
from edge_agent.core.stiffness import SimulatedStiffness, simulated_stiffness, stiffness_update
from physics_server import outputs
from physics_server.errors import SceneError
from physics_server.measure import Physics
from physics_server.scenes import load_scene
from physics_server.scenes.format import read_scene_file, scene_from_dict, scene_to_dict
from physics_server.scenes.model import Task
from physics_server.solvers import relax
from supervisor.runtime.inproc import TrainConfig, train


def _energy(net, hold, x0):
    r = relax(net, hold, x0=x0, method="newton", ftol=1e-13)
    assert r.success, r.message
    return r.energy, r.x


def _random_k(size=80, dof="k"):
    return load_scene("random", size=size, seed=2).with_learning(dof)


# --- the rule is the contrast's gradient ---------------------------------------------------

def test_k_rule_is_the_gradient_of_the_contrast_by_finite_differences():
    """dC/dk_e = 1/2 (delta_C^2 - delta_F^2) at fixed holds: the rule is -alpha_k times it."""
    scene = _random_k()
    task = scene.tasks()[0]
    physics = Physics(scene, ftol=1e-13)
    free = physics.relax_free(task, measure=False)
    clamped = physics.relax_clamped(task, free, 0.5, measure=False)
    net, free_hold, clamped_hold = physics.net, free.hold, clamped.hold
    rng = np.random.default_rng(0)
    for e in rng.choice(scene.tunable, 6, replace=False):
        rest = net.l[e] + net.L[e]
        rule = stiffness_update(1.0, float(free.s[e]), float(clamped.s[e]), float(rest), False)
        h = 1e-5 * net.k[e]
        C = []
        for sign in (+1, -1):
            k = net.k.copy()
            k[e] += sign * h
            perturbed = net.with_k(k)
            C.append(_energy(perturbed, clamped_hold, clamped.x)[0] - _energy(perturbed, free_hold, free.x)[0])
        fd = (C[0] - C[1]) / (2 * h)
        assert rule == pytest.approx(-fd, rel=1e-5, abs=1e-12)


def test_L_rule_with_unequal_stiffnesses_is_the_contrast_gradient_times_k():
    """dC/dL_e = -k_e (s_C - s_F): alpha (s_C - s_F) is gradient descent when the k are equal."""
    scene = _random_k(dof="L")
    net0 = scene.network
    k = net0.k * np.random.default_rng(1).uniform(0.5, 2.0, net0.n_edges)
    scene = scene.__class__(**{**scene.__dict__, "network": net0.with_k(k)})
    task = scene.tasks()[0]
    physics = Physics(scene, ftol=1e-13)
    free = physics.relax_free(task, measure=False)
    clamped = physics.relax_clamped(task, free, 0.5, measure=False)
    for e in (3, 17, 40):
        h = 1e-6
        C = []
        for sign in (+1, -1):
            L = physics.net.L.copy()
            L[e] += sign * h
            net = physics.net.with_L(L)
            C.append(_energy(net, clamped.hold, clamped.x)[0] - _energy(net, free.hold, free.x)[0])
        assert (C[0] - C[1]) / (2 * h) == pytest.approx(-k[e] * (clamped.s[e] - free.s[e]), rel=1e-5, abs=1e-12)


@pytest.mark.parametrize("kind", ["position", "force"])
def test_adjoint_gradient_in_k_and_L_matches_finite_differences_of_the_cost(kind):
    scene = _random_k(dof="both")
    task = scene.tasks()[0]
    if kind == "force":  # the tension of an edge at the output node, to a target 20 % above its own
        physics = Physics(scene, ftol=1e-13)
        out = task.outputs[0][0]
        e = int(np.flatnonzero((scene.network.edges == out).any(axis=1))[0])
        t = float(outputs.tensions(physics.net, physics.relax_free(task, measure=False).x, np.array([e]))[0])
        task = Task("force", inputs=task.inputs, outputs=(), forces=[(e, 1.2 * t)])
        scene = scene.__class__(**{**scene.__dict__, "task_sets": {"f": [task]}, "default_task_set": "f"})
    physics = Physics(scene, ftol=1e-13)
    free = physics.relax_free(task, measure=False)
    gL, gk = physics.cost_gradients(task, free)

    def cost(net):
        x = _energy(net, free.hold, free.x)[1]
        p2 = Physics(scene.__class__(**{**scene.__dict__, "network": net}), ftol=1e-13)
        state = p2.relax_free(task, measure=False)
        assert np.allclose(state.x, x, atol=1e-9)
        return 0.5 * float(np.sum(p2.output_residual(task, state, measured=False) ** 2))

    for i in (0, 5, len(scene.tunable) // 2):
        e = scene.tunable[i]
        for grad, attr, h in ((gk, "k", 1e-6), (gL, "L", 1e-7)):
            values = [getattr(physics.net, attr).copy() for _ in range(2)]
            values[0][e] += h
            values[1][e] -= h
            nets = [physics.net.with_k(v) if attr == "k" else physics.net.with_L(v) for v in values]
            fd = (cost(nets[0]) - cost(nets[1])) / (2 * h)
            assert grad[i] == pytest.approx(fd, rel=2e-4, abs=1e-11), (attr, e)


# --- the agent: numpy-free rule, bit for bit the physics' ---------------------------------

def _configure(dof="k", **over):
    fields = dict(run="r", step=0, edge="3", alpha=0.5, L=1.0, L_min=0.0, L_max=5.0, quantum=0.0, id="t.0.configure",
                  dof=dof, l=0.5, slack=False, k=2.0, k_min=0.5, k_max=8.0, k_quantum=0.0, alpha_k=3.0)
    fields.update(over)
    return Configure(**fields)


def test_agent_applies_the_k_rule_with_the_L_both_states_had():
    rng = np.random.default_rng(3)
    for dof in ("k", "both"):
        agent = EdgeAgent("r", "3")
        assert isinstance(agent.handle(_configure(dof)), Configured)
        for step in range(1, 30):
            sF, sC = rng.uniform(0.8, 2.5, 2).tolist()
            L0, k0 = agent.L, agent.k
            agent.handle(FreeLength(run="r", step=step, task="t", edge="3", s=sF, id=f"t.{step}.free"))
            reply = agent.handle(ClampedLength(run="r", step=step, task="t", edge="3", s=sC, id=f"t.{step}.clamped"))
            assert isinstance(reply, Actuated)
            dk = float(outputs.stiffness_update(3.0, np.array([sF]), np.array([sC]), np.array([0.5 + L0]),
                                                np.array([False]))[0])
            assert reply.dk_requested == dk  # the numpy rule of the physics, to the bit
            assert reply.k == min(max(k0 + dk, 0.5), 8.0) and reply.k_saturated == (not 0.5 <= k0 + dk <= 8.0)
            assert reply.dL_requested == (0.0 if dof == "k" else 0.5 * (sC - sF))
            assert reply.L == (L0 if dof == "k" else min(max(L0 + reply.dL_requested, 0.0), 5.0))
        snap = json.loads(json.dumps(agent.snapshot()))
        back = EdgeAgent.from_snapshot(snap)
        assert back.k == agent.k and back.L == agent.L and back.state() == agent.state()


def test_tension_only_spring_stores_nothing_when_slack():
    # slack in the free state (s < l + L): delta_F = 0, so dk = -(a/2) delta_C^2
    assert stiffness_update(2.0, 1.0, 1.8, 1.5, True) == pytest.approx(-0.09, rel=1e-12)
    assert stiffness_update(2.0, 1.0, 1.8, 1.5, False) == pytest.approx(-(0.09 - 0.25), rel=1e-12)


@pytest.mark.parametrize("over,text", [(dict(k_min=0.0), "0 < k_min < k_max"), (dict(k=9.0), "outside"),
                                       (dict(alpha_k=-1.0), "alpha_k"), (dict(l=-1.0), "natural length")])
def test_agent_refuses_senseless_stiffness_configuration(over, text):
    reply = EdgeAgent("r", "3").handle(_configure(**over))
    assert isinstance(reply, Refused) and reply.reason == "bad_value" and text in reply.text


def test_configure_with_k_lacking_its_fields_is_malformed_and_L_messages_are_unchanged():
    from edge_agent.errors import MalformedMessage
    with pytest.raises(MalformedMessage, match="lacks alpha_k"):
        _configure(alpha_k=None)
    plain = Configure(run="r", step=0, edge="3", alpha=0.5, L=1.0, L_min=0.0, L_max=5.0, quantum=0.0, id="")
    assert set(plain.to_map()) == {"v", "kind", "run", "step", "edge", "alpha", "L", "L_min", "L_max", "quantum", "id"}
    assert from_map(_configure().to_map()) == _configure()


def test_simulated_stiffness_keeps_range_and_grid():
    a = SimulatedStiffness(2.0, 0.5, 8.0, 0.25)
    assert a.move_to(2.3) == 2.25 and a.move_to(100.0) == 8.0 and a.move_to(-3.0) == 0.5
    assert SimulatedStiffness.from_snapshot(a.snapshot()).position == 0.5
    with pytest.raises(Exception, match="k_min must be > 0"):
        SimulatedStiffness(1.0, 0.0, 2.0)
    noisy = simulated_stiffness(edge="3", L=2.0, L_min=0.5, L_max=8.0, quantum=0.0, noise="0.01", seed="4")
    assert noisy.move_to(3.0) != 3.0 and abs(noisy.position - 3.0) < 0.1


# --- tasks ------------------------------------------------------------------------------------

def test_force_clamp_gives_the_nudged_tension_exactly_and_the_rule_learns_it():
    scene = load_scene("random", size=120, seed=0)
    task = scene.tasks()[0]
    out = task.outputs[0][0]
    e = int(np.flatnonzero((scene.network.edges == out).any(axis=1))[0])
    physics = Physics(scene, ftol=1e-12)
    t0 = float(outputs.tensions(physics.net, physics.relax_free(task, measure=False).x, np.array([e]))[0])
    force = Task("tension", inputs=task.inputs, outputs=(), forces=[(e, 1.5 * t0)])
    tunable = tuple(x for x in scene.tunable if x != e)
    scene = scene.__class__(**{**scene.__dict__, "task_sets": {"f": [force]}, "default_task_set": "f",
                               "tunable": tunable, "learns": (), "k_range": ()})
    physics = Physics(scene, ftol=1e-12)
    free = physics.relax_free(force, measure=False)
    clamped = physics.relax_clamped(force, free, 0.3, measure=False)
    t_free = outputs.tensions(physics.net, free.x, np.array([e]))[0]
    t_clamped = outputs.tensions(physics.net, clamped.x, np.array([e]))[0]
    assert t_clamped == pytest.approx(t_free + 0.3 * (1.5 * t0 - t_free), rel=1e-12)
    for dof in ("L", "k"):
        s = scene.with_learning(dof)
        result = train(s, TrainConfig.from_scene(s, max_steps=25, eta=0.5, alpha=1.0, alpha_k=20.0,
                                                 error_threshold=None))
        errors = [r.error_true for r in result.steps]
        assert result.failure is None and errors[-1] < 0.2 * errors[0], (dof, errors[0], errors[-1])
        assert min(r.alignment for r in result.steps) > 0.5
        assert result.final.cost < result.initial.cost


def test_relative_task_on_the_motion_divider_is_the_papers_closed_form_with_L_and_learned_with_k():
    scene = load_scene("motion-divider")
    A, B, alpha, eta = 2.0, 0.5, 0.16, 1.0
    cfg = TrainConfig.from_scene(scene, quantize=False, task_set="relative", alpha=alpha, max_steps=40,
                                 error_threshold=1e-3)
    with_L = train(scene, cfg)
    assert with_L.halted == "unlearnable" and len(with_L.steps) == 5
    for row in with_L.steps:  # Appendix F: dL1 = -dL2 = alpha eta (B - A/2), error |B - A/2|, every step
        assert row.dL_requested[0] == pytest.approx(alpha * eta * (B - A / 2), abs=1e-12)
        assert row.dL_requested[1] == pytest.approx(-alpha * eta * (B - A / 2), abs=1e-12)
        assert row.error_true == pytest.approx(abs(B - A / 2), abs=1e-12)
    with_k = train(scene.with_learning("k"), TrainConfig.from_scene(scene, quantize=False, task_set="relative",
                                                                   alpha=alpha, alpha_k=1.0, max_steps=60,
                                                                   error_threshold=1e-3))
    assert with_k.halted == "converged"
    k1, k2 = with_k.k_final
    assert k2 / (k1 + k2) == pytest.approx(B / A, abs=1e-3)  # y1_F - y1_0 = A k2 / (k1 + k2)


def test_each_degree_of_freedom_learns_the_allostery_task_aligned_with_the_gradient():
    for dof in ("L", "k", "both"):
        scene = _random_k(size=150, dof=dof)
        result = train(scene, TrainConfig.from_scene(scene, max_steps=30, alpha_k=2.0))
        assert result.failure is None
        assert result.final.errors["allostery"] < 0.5 * result.initial.errors["allostery"], dof
        assert all(r.alignment > 0.8 for r in result.steps), dof
        assert (result.k_final is None) == (dof == "L")
        if dof == "k":
            assert result.L_final == result.L_initial


# --- the scene file ---------------------------------------------------------------------------

def test_scene_format_2_round_trips_learning_and_new_tasks(tmp_path):
    scene = load_scene("motion-divider").with_learning("both")
    d = scene_to_dict(scene)
    assert d["version"] == 2
    back = scene_from_dict(json.loads(json.dumps(d)))
    assert back.learns == scene.learns and back.k_range == scene.k_range
    assert back.task_sets["relative"] == scene.task_sets["relative"]
    # a version-1 file (every edge learns L) still loads
    old = scene_to_dict(load_scene("symmetry-sim"))
    old["version"] = 1
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(old))
    assert read_scene_file(path).learns == ("L",) * 5


def test_learning_k_on_a_non_tunable_edge_or_outside_its_range_is_named():
    d = scene_to_dict(load_scene("symmetry-sim"))
    d["tunable"] = [0, 1]
    d["edges"][3]["learns"] = "k"
    with pytest.raises(SceneError, match=r"edges\[3\].learns: 'k' on an edge that is not tunable"):
        scene_from_dict(d)
    del d["edges"][3]["learns"]
    d["task_sets"]["two-output"][0].pop("outputs")
    with pytest.raises(SceneError, match="outputs: missing .a task needs outputs or forces."):
        scene_from_dict(d)


def test_a_turnbuckle_fault_refuses_before_the_stiffness_moves():
    """Learning both: a turnbuckle that faults without moving refuses the clamped length with
    nothing changed, so the stiffness must not have moved either (the message can be retried)."""
    from edge_agent.errors import ActuatorError

    class Stuck(SimulatedStiffness):  # a turnbuckle (same grid) that never moves
        def move_to(self, target):
            raise ActuatorError("jammed")

    agent = EdgeAgent("r", "3", actuator_factory=lambda L, lo, hi, q: Stuck(L, max(lo, 1e-9), hi, q))
    agent.handle(_configure("both", L_min=0.5))
    agent.handle(FreeLength(run="r", step=1, task="t", edge="3", s=1.2, id="t.1.free"))
    before = agent.snapshot()
    reply = agent.handle(ClampedLength(run="r", step=1, task="t", edge="3", s=1.9, id="t.1.clamped"))
    assert isinstance(reply, Refused) and "did not move" in reply.text
    assert agent.k == 2.0 and agent.snapshot()["stiffness"] == before["stiffness"]
