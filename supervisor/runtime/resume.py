"""Going on with an in-process run that stopped part-way (a device fault, an operator's
``stop``, a Ctrl-C, a crash): ``clnet train --resume DIR`` on a record written in process
(and ``clnet lab --resume DIR``, whose measured step cannot be redone: ``retry_undone``).

The agents come back from the record's state files (``journal.load_agents``: each device
re-read, the device is the truth), the physics from its memory (``physics.mem``: the warm
starts, so the solves are the uninterrupted run's to the bit), the Trainer from the rows
(``resumed``/``go_on``, which the bus supervisor's resume uses too). The step that
did not finish is done again with the very same requests: an edge that completed it
answers from its reply cache without moving, an edge whose move faulted takes the step's
free length again and retries the move.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping, Optional, Sequence

from edge_agent.core.agent import EdgeAgent
from edge_agent.protocol import ClampedLength, FreeAck, Refused, expect, request_id


from supervisor.errors import TrainingError
from supervisor.runtime.inproc import InProcTransport, RunResult, StepRecord, TrainConfig, edge_id
from supervisor.runtime.journal import InProcJournal, load_agents, load_physics
from supervisor.runtime.record import RunRecord


def resume_inproc(scene, config: TrainConfig, tasks: Optional[Sequence], record: RunRecord, journal: InProcJournal,
                  actuator: Any, on_step: Optional[Callable[[StepRecord], None]] = None,
                  stiffness: Any = None) -> RunResult:
    """The recorded in-process run of ``scene`` from its next step (``stiffness``: the plug-in
    of the edges' springs, None: the simulated one); TrainingError when the record lacks the
    agents' or the physics' state."""
    state = resumed(record, record.read_run()["options"], scene)
    if state.k is not None:  # edges that learn k go on from the recorded k too
        scene = replace(scene, network=scene.network.with_k(state.k))
    from physics_server.measure import Physics  # late: a bus supervisor imports this module, and needs no scipy
    physics = Physics(scene, solver=config.solver, ftol=state.ftol if state.ftol is not None else config.ftol,
                      noise=config.noise, seed=config.seed, L=state.L)
    if not load_physics(record.dir, physics):
        raise TrainingError(f"{record.dir} holds no physics memory (physics.mem): it was not written in process "
                            "by this version")
    journal.attach(physics)
    agents = load_agents(record.dir, config.run, [edge_id(e) for e in physics.tunable], actuator, stiffness)
    return go_on(physics, InProcTransport(agents, journal), scene, config, tasks, config.run, state, on_step)


def retry_undone(agents: Mapping[str, EdgeAgent], failed: Mapping[str, Any], run: str, token: str) -> list[str]:
    """The moves a failed step left undone, tried again without measuring it again (the lab:
    a new photo would give other lengths): each such edge gets its own free length again
    (its memory: re-arms a faulted move) and the step's very clamped length (``undone``, the
    request id the step had). The edges retried; TrainingError for one that fails again."""
    step, task = int(failed["step"]), str(failed["task"])
    retried = []
    for edge, s in dict(failed.get("undone") or {}).items():
        agent = agents[edge]
        memory = agent.memory
        if memory is None or memory.step != step or memory.task != task:
            continue  # it completed the step after all (a restart found its move done)
        expect(agent.handle(memory), FreeAck)
        clamped = ClampedLength(run=run, step=step, task=task, edge=edge, s=float(s),
                                id=request_id(f"{token}.{step}", "clamped"))
        reply = agent.handle(clamped)
        if isinstance(reply, Refused):
            raise TrainingError(f"edge {edge}: the move of step {step} failed again: {reply.text}")
        retried.append(edge)
    return retried


@dataclass(frozen=True)
class Resumed:
    """Where the recorded run stands: the Trainer's Resume, the L and step to go on from."""

    trainer: object  # supervisor.runtime.inproc.Resume
    L: list
    first_step: int
    ftol: Optional[float]
    request_token: str  # the recorded run's: a repeated request is then the very same message
    k: Optional[list] = None  # every edge's k, where the run learns k


def resumed(record, options: dict, scene) -> Resumed:
    """From the record of a run whose supervisor stopped; ValueError when the options differ."""
    import numpy as np

    from supervisor.runtime.inproc import Evaluation, Resume
    from supervisor.cli.cmd_train import RUN_OPTIONS
    start = record.read_run()
    differ = sorted(k for k in RUN_OPTIONS if start["options"].get(k) != options.get(k))
    if differ:
        shown = ", ".join(f"--{k.replace('_', '-')} {start['options'].get(k)!r} (given {options.get(k)!r})"
                          for k in differ)
        raise ValueError(f"--resume: the recorded run had other options: {shown}")
    rows = record.rows()  # per-edge columns mapped from edges.f64 where they are there
    L = np.array(scene.network.L, dtype=float)
    L[np.asarray(scene.tunable, dtype=np.int64)] = rows[-1]["L"] if rows else start["L_initial"]
    accuracy = start.get("accuracy")
    k = None
    if rows and "k" in rows[-1]:
        k = np.array(scene.network.k, dtype=float)
        k[np.asarray(scene.tunable, dtype=np.int64)] = rows[-1]["k"]
        k = k.tolist()
    return Resumed(Resume(rows, start["L_initial"], Evaluation(start["initial"]["errors"], start["initial"]["costs"]),
                          accuracy),
                   L.tolist(), (int(rows[-1]["step"]) + 1) if rows else 1,
                   None if not accuracy else float(accuracy["ftol"]), start.get("request_token") or "", k)


def go_on(physics, transport, scene, config, tasks, run: str, resume: Resumed, on_step):
    """The recorded run, from its next step (the agents keep their configuration)."""
    from dataclasses import replace

    import numpy as np

    from supervisor.runtime.inproc import Trainer
    cfg = replace(config, run=run)
    scale = float(np.max(np.abs(resume.trainer.L_initial), initial=1.0))  # as the Trainer of the start had it
    trainer = Trainer(physics, transport, tasks or scene.tasks(cfg.task_set), cfg, first_step=resume.first_step,
                      L_scale=scale, request_token=resume.request_token or None)
    return trainer.run(on_step, resume=resume.trainer)
