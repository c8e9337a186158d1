"""The next step's free relax asked ahead (PROTOCOL.md section 5, relaxing ahead).

The Trainer asks a port that offers ``relax_free_ahead`` for the next step's free relax at
the end of every step the halting rules let go on, with that step's task, and never after
the last; the bus port's request then equals, as the physics service compares them, the
delivering request the next step sends (so the service answers it from the relax done
ahead: tests/test_service.py)."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from physics_server.scenes import initial_L, load_scene
from physics_server.service import _undelivered
from physics_server.wire_arrays import pack_f64
from supervisor.runtime import bus
from supervisor.runtime.inproc import TrainConfig, build


def test_the_trainer_asks_each_next_free_relax_ahead_with_its_task_and_none_after_the_last():
    scene = load_scene("symmetry-sim")
    cfg = TrainConfig.from_scene(scene, max_steps=5, error_threshold=1e-30, task_set="one-output")
    trainer = build(scene, cfg, initial_L(scene, seed=1))   # detuned: it trains every step
    asked: list[tuple[int, str, int]] = []
    trainer.physics.relax_free_ahead = lambda step, task: asked.append((step, task.name, trainer.machine.step))
    result = trainer.run()
    assert len(result.steps) == 5, result.halt
    # asked during step n (the machine still at n) for step n + 1, the tasks alternating as trained
    assert [(s, t) for s, t, _ in asked] == [(r.step + 1, nxt.task) for r, nxt in zip(result.steps, result.steps[1:])]
    assert [at for _, _, at in asked] == [r.step for r in result.steps[:-1]]
    assert len({t for _, t, _ in asked}) == 2


def test_the_bus_ports_free_request_asked_ahead_equals_the_delivering_one_but_for_delivery():
    port = object.__new__(bus.RemotePhysics)   # no session: only the requests are built here
    port.run, port.solver, port._ftol = "r", "auto", 1e-11
    port.learns_k = np.zeros(2, dtype=bool)
    port.step, port._token = 3, "tok.3"
    port._pending = (pack_f64([0.7, 0.8]), 3)           # the update of step 3, not sent yet
    task = SimpleNamespace(name="y_source=eq")
    ahead = port._relax_request("free", task, None, {"measure": True, "remember": True, "deliver": False}, None,
                                step=4)
    port.step, port._token = 4, "tok.4"                 # begin_step(4)
    delivering = port._relax_request("free", task, None, {"measure": True, "remember": True, "deliver": True}, None)
    assert ahead.step == delivering.step == 4 and ahead.options["L"] == delivering.options["L"]
    assert delivering.options["deliver"] and delivering.options["id"] and not ahead.options["deliver"]
    assert _undelivered(ahead) == _undelivered(delivering)
