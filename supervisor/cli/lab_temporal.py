"""`clnet lab SCENE --rehearse --rule temporal`: the temporal rule at a (rehearsed) bench.

The teacher (supervisor/runtime/temporal.py) drives the outputs along its sawtooth; each
tick is a camera frame: the physics service of the bench (physics_server/lab/service.py,
``MeasuredService``) is asked the tick's relax and measures instead, and each edge's agent
gets its length sample from the tracked positions and moves its actuator (by default a
continuous simulated turnbuckle; no quantum). In this process (`--transport inproc`) the
service answers through a loopback session and the agents are called directly; over the
bus (`--transport zenoh`) the physics server hosts the same service, each agent is a
process: the same requests and answers, so both end at the same L to the bit. A person
cannot serve as the actuator: the rule moves L within about tau_K of each fast ramp, every
period. A device that fails on a tick ends the run; the summary's ``failed_tick`` says
which edges took the tick and what every device holds."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Optional

from supervisor.cli.temporal_args import _report, finish_failed, traced


def refusal(args: argparse.Namespace, transport: str) -> Optional[str]:
    """The line `clnet lab --rule temporal` is refused with (None: it can run)."""
    if args.actuator == "operator":
        return ("--actuator operator cannot serve --rule temporal: a person cannot turn within tau_K of each "
                "fast ramp, every period; rehearse it with the simulated continuous turnbuckle")
    if not args.rehearse:
        return "--rule temporal at a real bench needs a camera at a frame rate and motors: rehearse it (--rehearse)"
    return None


def bench_precision(lab_dir: Optional[str]) -> tuple[int, float]:
    """(frames, the tracker's precision in scene units at the coarsest frame's scale; 0: unknown)
    from the lab record."""
    from physics_server.lab.record import LINES
    from physics_server.lab.trust import TRACKER_PRECISION_PX
    path = Path(lab_dir) / LINES if lab_dir else None
    if path is None or not path.exists():
        return 0, 0.0
    lines = [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines() if x.strip()]
    scales = [float(x["calibration"]["scale"]) for x in lines if (x.get("calibration") or {}).get("scale")]
    return len(lines), (TRACKER_PRECISION_PX / min(scales) if scales else 0.0)


def run_lab_temporal(args: argparse.Namespace, lab_dir: Optional[str]) -> int:
    from edge_agent.errors import ActuatorError
    from physics_server.camera import TrackingError
    from physics_server.errors import PhysicsError
    from physics_server.lab import MeasuredService, RehearsalBench
    from physics_server.lab.hosting import rehearsal_options
    from physics_server.lab.temporal import bench_needs
    from supervisor.cli import cmd_train
    from supervisor.cli.cmd_lab import Loopback, Reporting
    from supervisor.cli.cmd_scene import load_scene_noting
    from supervisor.cli.temporal_args import temporal_config
    from supervisor.errors import TrainingError
    from supervisor.runtime.bus import RemotePhysics
    from supervisor.runtime.inproc import InProcTransport, make_agents
    from supervisor.runtime.journal import StepFailed
    from supervisor.runtime.record import RunRecord, dumps
    from supervisor.runtime.temporal import TemporalTeacher
    from supervisor.runtime.temporal_bus import BusTicks
    args.no_quantize = True   # continuous turnbuckles
    try:
        scene = load_scene_noting(args.scene, size=args.size, seed=args.seed)
        cfg = temporal_config(args, scene)
        actuator = cmd_train.actuator_choice(args)
        run_id = f"lab-{args.seed}"
        service = MeasuredService(run_id, scene, RehearsalBench(scene, seed=args.seed,
                                                                **rehearsal_options(args.lab_option)), lab_dir)
        physics = RemotePhysics(Loopback(service), run_id, scene, None, solver=args.solver, ftol=args.ftol,
                                noise=0.0, seed=args.seed, task_sets=[cfg.task_set or scene.default_task_set])
        agents = make_agents(run_id, physics.tunable, actuator)
    except (ValueError, LookupError, PhysicsError, TrackingError, ActuatorError) as exc:
        print(f"clnet lab: {exc}", file=sys.stderr)
        return 2
    record = RunRecord(args.out, replace=args.force) if args.out else None
    port = BusTicks(physics, Reporting(InProcTransport(agents), service), run_id, cfg.alpha)
    edges = traced(port, physics, record, cfg)

    def on_period(rec) -> None:
        if record is not None:
            record.write_step({"step": rec.period, "rule": "temporal", **rec.as_dict()})
        if not args.quiet:
            print(f"period {rec.period:4d}  error {rec.error:.4g}  nudge {rec.eta:.3g}  "
                  f"in range {100 * rec.in_range:.0f}%  frames {service.measured}", file=sys.stderr)

    started = time.perf_counter()
    try:
        teacher = TemporalTeacher(physics, scene.tasks(cfg.task_set), cfg, edges)
        result = teacher.run(on_period)
    except StepFailed as exc:
        return finish_failed(args, scene, exc, record, {"transport": "inproc", "bench": "rehearsal",
                                                        "wall_s": time.perf_counter() - started})
    except (TrainingError, ValueError) as exc:   # a frame that cannot be tracked fails its tick
        print(f"clnet lab: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("clnet lab: interrupted", file=sys.stderr)
        return 130
    finally:
        edges.close()
        if record is not None:
            record.close()
    frames, precision = bench_precision(lab_dir)
    needs = bench_needs(teacher.params, edges.amplitude, precision)
    wall = time.perf_counter() - started
    summary = {"scene": scene.name, "transport": "inproc", "bench": "rehearsal", **result.summary(),
               "error_threshold": cfg.error_threshold, "wall_s": wall, "frames": service.measured,
               "tick_wall_s": wall / max(service.measured, 1), "bench_needs": needs.as_dict()}
    if record is not None:
        summary["record"] = str(record.dir)
        record.write_summary(summary)
    _report(summary)
    unit = str(scene.units.get("length", "")) if isinstance(scene.units, dict) else ""
    for line in needs.lines(unit, "time unit"):
        print(f"a real bench needs: {line}", file=sys.stderr)
    print(f"  lab: {service.measured} frames, {summary['tick_wall_s']:.3g} s a tick", file=sys.stderr)
    if args.json:
        print(dumps(summary))
    return {"error-threshold": 0, "period-limit": 0, "below-range": 0}.get(result.halted, 3)
