"""The agent part of one in-process learning step: one EdgeAgent per edge against one AgentBank.

    python benchmarks/bench_bank.py [--sizes 5000,100000] [--repeat 3]

Per size: the random scene (seed 0), its free and clamped states relaxed once (their times
are printed for reference: the physics of the same step), then repeated steps of the
agent part only, fed the measured lengths of those states:

- per-edge: what ``Trainer.step`` does today: a FreeLength per edge, ``InProcTransport``,
  ``expect`` and the echo check, then a ClampedLength per edge, ``expect``, and the arrays
  of L, dL_requested, dL_done and the saturated edges;
- bank: ``BankTransport.free_all`` and ``clamped_all`` (arrays in, arrays out);
- the phase machine's barrier, timed apart: per edge (``ack_free`` and ``record_update``
  for every edge, then ``begin_update``: what the per-edge path pays) and in one call a
  phase (``ack_free_all``, ``record_updates``, ``begin_update_values``: the bank path's).

Each figure is the best of ``--repeat`` steps. The learned L of both paths is checked to be
the same, bit for bit, after the steps. Prints a Markdown table.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one BLAS thread on 2 shared cores
if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from edge_agent.protocol import Actuated, ClampedLength, Configure, FreeAck, FreeLength, expect  # noqa: E402
from physics_server.measure import Physics  # noqa: E402
from physics_server.scenes import load_scene  # noqa: E402
from supervisor.runtime.bank_port import BankTransport  # noqa: E402
from supervisor.runtime.inproc import InProcTransport, TrainConfig, make_agents  # noqa: E402
from supervisor.runtime.phases import PhaseMachine, TaskSchedule  # noqa: E402


def per_edge_step(transport: InProcTransport, run: str, ids: list[str], step: int, task: str,
                  s_free: np.ndarray, s_clamped: np.ndarray) -> tuple:
    """The agent lines of Trainer.step, without the phase machine: (L, requested, done, saturated)."""
    sent = dict(zip(ids, s_free.tolist()))
    msgs = [FreeLength(run=run, step=step, task=task, edge=i, s=s) for i, s in sent.items()]
    for ack in (expect(r, FreeAck) for r in transport.exchange(msgs)):
        if ack.s != sent.get(ack.edge) or ack.task != task:
            raise RuntimeError("echo")
    msgs = [ClampedLength(run=run, step=step, task=task, edge=i, s=s) for i, s in zip(ids, s_clamped.tolist())]
    acts = {a.edge: a for a in (expect(r, Actuated) for r in transport.exchange(msgs))}
    return (np.array([acts[i].L for i in ids]), np.array([acts[i].dL_requested for i in ids]),
            np.array([acts[i].dL_done for i in ids]), [int(i) for i in ids if acts[i].saturated])


def bank_step(port: BankTransport, step: int, task: str, s_free: np.ndarray, s_clamped: np.ndarray) -> tuple:
    port.free_all(step, task, s_free)
    update = port.clamped_all(step, task, s_clamped)
    return update.L, update.dL_requested, update.dL_done, np.flatnonzero(update.saturated).tolist()


def machine_step(machine: PhaseMachine, ids: list[str], L: np.ndarray) -> None:
    """The barrier edge by edge, as the per-edge path feeds it."""
    plan = machine.begin_step()
    for i in ids:
        machine.ack_free(plan.step, i)
    machine.begin_clamped()
    for i, x in zip(ids, L.tolist()):
        machine.record_update(plan.step, i, x)
    machine.begin_update()
    machine.end_step()


def machine_step_bulk(machine: PhaseMachine, L: np.ndarray) -> None:
    """The barrier in one call a phase, as the bank path feeds it."""
    plan = machine.begin_step()
    machine.ack_free_all(plan.step)
    machine.begin_clamped()
    machine.record_updates(plan.step, L)
    machine.begin_update_values()
    machine.end_step()


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def measure(size: int, repeat: int) -> dict:
    scene = load_scene("random", size=size)
    cfg = TrainConfig.from_scene(scene, calibrate=False, diagnostics=False)
    physics = Physics(scene, solver=cfg.solver, ftol=cfg.ftol)
    task = scene.tasks(cfg.task_set)[0]
    t0 = time.perf_counter()
    free = physics.relax_free(task)
    t1 = time.perf_counter()
    clamped = physics.relax_clamped(task, free, cfg.eta)
    t2 = time.perf_counter()
    tunable = [int(e) for e in physics.tunable]
    gather = np.asarray(tunable)
    s_free, s_clamped = free.s_measured[gather], clamped.s_measured[gather]
    net, ids = physics.net, [str(e) for e in tunable]
    args = (0, cfg.alpha, net.L[gather], net.L_min[gather], net.L_max[gather], cfg.quantum)

    agents = InProcTransport(make_agents(cfg.run, tunable))
    agents.exchange(_configure_msgs(cfg.run, ids, *args))
    port = BankTransport(cfg.run, tunable)
    port.configure_all(*args)
    steps = iter(range(1, 10 * repeat + 10))
    t_edge = best(lambda: per_edge_step(agents, cfg.run, ids, next(steps), task.name, s_free, s_clamped), repeat)
    steps = iter(range(1, 10 * repeat + 10))
    t_bank = best(lambda: bank_step(port, next(steps), task.name, s_free, s_clamped), repeat)
    machine = PhaseMachine(ids, TaskSchedule((task.name,)))
    t_machine = best(lambda: machine_step(machine, ids, s_free), repeat)
    bulk = PhaseMachine(ids, TaskSchedule((task.name,)))
    t_bulk = best(lambda: machine_step_bulk(bulk, s_free), repeat)
    L_edge = np.array([agents.agents[i].L for i in ids])
    assert L_edge.tobytes() == port.bank.L.tobytes(), "per-edge and bank L differ"
    return {"edges": size, "tunable": len(tunable), "relax_free": t1 - t0, "relax_clamped": t2 - t1,
            "per_edge": t_edge, "bank": t_bank, "machine": t_machine, "machine_bulk": t_bulk}


def _configure_msgs(run: str, ids: list[str], step: int, alpha: float, L: np.ndarray, L_min: np.ndarray,
                    L_max: np.ndarray, quantum: float) -> list[Configure]:
    return [Configure(run=run, step=step, edge=i, alpha=float(alpha), L=float(a), L_min=float(b), L_max=float(c),
                      quantum=float(quantum)) for i, a, b, c in zip(ids, L.tolist(), L_min.tolist(), L_max.tolist())]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="5000,100000")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print("| edges | tunable | relax free s | relax clamped s | agents per-edge s | agents bank s | speed-up "
          "| phase machine per edge s | phase machine bulk s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for size in (int(s) for s in args.sizes.split(",")):
        r = measure(size, args.repeat)
        print(f"| {r['edges']} | {r['tunable']} | {r['relax_free']:.3f} | {r['relax_clamped']:.3f} "
              f"| {r['per_edge']:.4f} | {r['bank']:.4f} | {r['per_edge'] / r['bank']:.0f}x | {r['machine']:.4f} "
              f"| {r['machine_bulk']:.5f} |",
              flush=True)


if __name__ == "__main__":
    main()
