"""`clnet lab SCENE --rehearse --rule temporal`: the temporal rule at a (rehearsed) bench.

The teacher (supervisor/runtime/temporal.py) drives the outputs along its sawtooth; each
tick is a camera frame (physics_server/lab/temporal.py: ``MeasuredTicks``), and each
edge's ``TemporalEdge`` takes its length sample from the tracked positions and moves a
continuous simulated turnbuckle (no quantum). In this process only: the bench's measured
ticks are not served over the bus (`clnet train --rule temporal --transport zenoh` is). A person cannot serve as the actuator: the rule moves L within about
tau_K of each fast ramp, every period."""
from __future__ import annotations

import argparse
import sys
import time
from typing import Optional

from supervisor.cli.temporal_args import _report

ACTUATORS = (None, "simulated")  # the continuous turnbuckle the rehearsal moves


def refusal(args: argparse.Namespace, transport: str) -> Optional[str]:
    """The line `clnet lab --rule temporal` is refused with (None: it can run)."""
    if args.actuator == "operator":
        return ("--actuator operator cannot serve --rule temporal: a person cannot turn within tau_K of each "
                "fast ramp, every period; rehearse it with the simulated continuous turnbuckle")
    if args.actuator not in ACTUATORS:
        return (f"--rule temporal at the bench moves simulated continuous turnbuckles; --actuator "
                f"{args.actuator} is not wired to its edges")
    if transport != "inproc":
        return ("--rule temporal at the bench runs in process only: its measured ticks are not served over "
                "the bus (clnet train --rule temporal --transport zenoh is); use --transport inproc")
    if not args.rehearse:
        return "--rule temporal at a real bench needs a camera at a frame rate and motors: rehearse it (--rehearse)"
    return None


def run_lab_temporal(args: argparse.Namespace, lab_dir: Optional[str]) -> int:
    from physics_server.camera import TrackingError
    from physics_server.errors import PhysicsError
    from physics_server.lab import RehearsalBench
    from physics_server.lab.hosting import rehearsal_options
    from physics_server.lab.temporal import MeasuredTicks, bench_needs
    from supervisor.cli.cmd_scene import load_scene_noting
    from supervisor.runtime.record import RunRecord, dumps
    from supervisor.runtime.temporal import TemporalConfig, TemporalTeacher
    try:
        scene = load_scene_noting(args.scene, size=args.size, seed=args.seed)
        cfg = TemporalConfig.from_scene(
            scene, alpha=args.alpha, eta=args.eta, error_threshold=args.error_threshold, max_periods=args.steps,
            quantum=0.0, task_set=args.task, tau_s=args.tau_s, tau_f=args.tau_f, tau_K=args.tau_k,
            theta=args.theta, rate=args.rate, ticks=args.ticks, eta_start=args.eta_start)
        port = MeasuredTicks(scene, RehearsalBench(scene, seed=args.seed, **rehearsal_options(args.lab_option)),
                             lab_dir)
        started = time.perf_counter()
        teacher = TemporalTeacher(port, scene.tasks(cfg.task_set), cfg)
    except (ValueError, LookupError, PhysicsError, TrackingError) as exc:
        print(f"clnet lab: {exc}", file=sys.stderr)
        return 2
    record = RunRecord(args.out, replace=args.force) if args.out else None

    def on_period(rec) -> None:
        if record is not None:
            record.write_step({"step": rec.period, "rule": "temporal", **rec.as_dict()})
        if not args.quiet:
            print(f"period {rec.period:4d}  error {rec.error:.4g}  nudge {rec.eta:.3g}  "
                  f"in range {100 * rec.in_range:.0f}%  frames {port.frames}", file=sys.stderr)

    try:
        result = teacher.run(on_period)
    except (TrackingError, PhysicsError, ValueError) as exc:
        print(f"clnet lab: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("clnet lab: interrupted", file=sys.stderr)
        return 130
    finally:
        if record is not None:
            record.close()
    needs = bench_needs(teacher.params, port.amplitude, port.precision)
    wall = time.perf_counter() - started
    summary = {"scene": scene.name, "transport": "inproc", "bench": "rehearsal", **result.summary(),
               "error_threshold": cfg.error_threshold, "wall_s": wall, "frames": port.frames,
               "tick_wall_s": wall / max(port.frames, 1), "bench_wall_s": port.wall_s / max(port.frames, 1),
               "record_wall_s": port.record_s / max(port.frames, 1),
               "bench_needs": needs.as_dict()}
    if record is not None:
        summary["record"] = str(record.dir)
        record.write_summary(summary)
    _report(summary)
    unit = str(scene.units.get("length", "")) if isinstance(scene.units, dict) else ""
    for line in needs.lines(unit, "time unit"):
        print(f"a real bench needs: {line}", file=sys.stderr)
    print(f"  lab: {port.frames} frames, {summary['tick_wall_s']:.3g} s a tick ({summary['bench_wall_s']:.3g} s "
          f"photographing and tracking, {summary['record_wall_s']:.3g} s recording)", file=sys.stderr)
    if args.json:
        print(dumps(summary))
    return {"error-threshold": 0, "period-limit": 0, "below-range": 0}.get(result.halted, 3)
