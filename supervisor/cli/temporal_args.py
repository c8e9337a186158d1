"""`--rule temporal` of `clnet train`: the rule's options and its in-process run.

The rule is chosen once, where the run starts; its parameters are options with defaults
(supervisor/runtime/temporal.py, docs/TEMPORAL.md). Over the bus (`--transport zenoh`,
`python -m supervisor`) the same teacher drives the ticks through the bus port
(supervisor/runtime/temporal_bus.py); the agents learn the rule from their configure."""
from __future__ import annotations

import argparse
import sys
import time

from supervisor.cli import options
from supervisor.runtime.record import RunRecord, dumps

RULES = ("contrastive", "temporal")


def add_temporal_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rule", choices=RULES, default="contrastive",
                   help="contrastive: the paper's phases, dL = alpha (s_C - s_F); temporal: no phases, each "
                        "edge's implicit memory of a sawtooth drive (docs/TEMPORAL.md)")
    g = p.add_argument_group("temporal rule (with --rule temporal)")
    g.add_argument("--tau-s", type=options.positive_float, help="slow ramp, clamped -> free (default 1000)")
    g.add_argument("--tau-f", type=options.positive_float, help="fast ramp, free -> clamped (default 0.01)")
    g.add_argument("--tau-k", type=options.positive_float, help="the memory's time scale tau_K (default 1)")
    g.add_argument("--theta", type=options.positive_float,
                   help="response threshold, a length (default: from the scene's first nudge)")
    g.add_argument("--rate", type=options.positive_float, help="dL/dt per unit of g(u) (default alpha / tau_K)")
    g.add_argument("--ticks", type=options.positive_int, help="samples a period, in [2, 10000] (default 8)")
    g.add_argument("--eta-start", type=options.positive_float,
                   help="the teacher's first nudge (default eta / 4; raised as the error falls, up to eta)")


TEMPORAL_OPTIONS = ("tau_s", "tau_f", "tau_k", "theta", "rate", "ticks", "eta_start")


def temporal_argv(args: argparse.Namespace) -> list[str]:
    """The rule and its options for the bus supervisor's command line (launcher.train_argv)."""
    if getattr(args, "rule", "contrastive") != "temporal":
        return []
    out = ["--rule", "temporal"]
    for name in TEMPORAL_OPTIONS:
        value = getattr(args, name, None)
        if value is not None:
            out += [f"--{name.replace('_', '-')}", str(value)]
    return out


def temporal_config(args: argparse.Namespace, scene):
    """The run's TemporalConfig from the command line (ValueError naming a bad option)."""
    from supervisor.runtime.temporal import TemporalConfig
    return TemporalConfig.from_scene(
        scene, alpha=args.alpha, eta=args.eta, error_threshold=args.error_threshold,
        max_periods=args.steps, quantum=0.0 if args.no_quantize else None, task_set=args.task,
        tau_s=args.tau_s, tau_f=args.tau_f, tau_K=args.tau_k, theta=args.theta, rate=args.rate,
        ticks=args.ticks, eta_start=args.eta_start)


def temporal_refusal(args: argparse.Namespace) -> str | None:
    """What is wrong with a temporal run's options (None: nothing), found before a bus run
    starts any process."""
    from physics_server.scenes import load_scene
    try:
        temporal_config(args, load_scene(args.scene, size=args.size, seed=args.seed))
    except (ValueError, LookupError) as exc:
        return str(exc)
    if getattr(args, "resume", False) or getattr(args, "trials", False):
        return "--rule temporal runs from the start, one trial: no --resume, no --trials"
    return None


def run_temporal(args: argparse.Namespace) -> int:
    from physics_server.measure import Physics
    from supervisor.cli.cmd_scene import load_scene_noting
    from supervisor.runtime.temporal import InprocEdges, TemporalTeacher
    try:
        scene = load_scene_noting(args.scene, size=args.size, seed=args.seed)
        cfg = temporal_config(args, scene)
    except (ValueError, LookupError) as exc:
        print(f"clnet train: {exc}", file=sys.stderr)
        return 2
    record = RunRecord(args.out, replace=args.force) if args.out else None
    started = time.perf_counter()
    physics = Physics(scene, solver=args.solver, ftol=args.ftol)
    edges = traced(InprocEdges(physics), physics, record, cfg)
    try:
        result = TemporalTeacher(physics, scene.tasks(cfg.task_set), cfg, edges).run(period_writer(args, record))
    except KeyboardInterrupt:
        print("clnet train: interrupted", file=sys.stderr)
        return 130
    except ValueError as exc:
        print(f"clnet train: {exc}", file=sys.stderr)
        return 2
    finally:
        edges.close()
        if record is not None:
            record.close()
    return finish_temporal(args, scene, cfg, result, record, {"wall_s": time.perf_counter() - started})


def run_temporal_bus(args: argparse.Namespace, scene, physics, transport, record) -> int:
    """The bus supervisor's temporal run: the same teacher, its ticks over the bus."""
    from supervisor.runtime.temporal import TemporalTeacher
    from supervisor.runtime.temporal_bus import BusTicks
    from supervisor.runtime.journal import StepFailed
    cfg = temporal_config(args, scene)
    started = time.perf_counter()
    port = BusTicks(physics, transport, physics.run, cfg.alpha)
    edges = traced(port, physics, record, cfg)
    extra = {"transport": "zenoh", "run": physics.run}
    try:
        result = TemporalTeacher(physics, scene.tasks(cfg.task_set), cfg, edges).run(period_writer(args, record))
    except StepFailed as exc:   # a device's fault: the record says what every device holds
        return finish_failed(args, scene, exc, record, dict(extra, wall_s=time.perf_counter() - started))
    finally:
        edges.close()
        if record is not None:
            record.close()
    bus_figures = {"physics_calls": physics.calls, "messages_out": transport.messages_out,
                   "messages_in": transport.messages_in, "samples_delivered": port.samples_sent}
    return finish_temporal(args, scene, cfg, result, record,
                           dict(extra, wall_s=time.perf_counter() - started, bus=bus_figures))


def traced(edges, physics, record, cfg):
    """``edges`` with the sawtooth kept in the record (samples.jsonl, supervisor/runtime/sample_trace.py)."""
    from supervisor.runtime.sample_trace import SampleTrace
    return SampleTrace(edges, physics.tunable, record.dir if record is not None else None, cfg.max_periods)


def finish_failed(args: argparse.Namespace, scene, exc, record, extra: dict) -> int:
    """A tick a device failed: the summary names it (``failed_tick``: which edges took it,
    every device's L) and the run exits 1."""
    failed = exc.failed.as_dict()
    failed["tick"] = failed.pop("step")
    summary = {"scene": scene.name, "rule": "temporal", "halted": "failed", "halt_message": str(exc),
               "failed_tick": failed, "L": failed["L"], **extra}
    if record is not None:
        summary["record"] = str(record.dir)
        record.write_summary(summary)
    print(f"clnet: {exc}", file=sys.stderr)
    if args.json:
        print(dumps(summary))
    return 1


def period_writer(args: argparse.Namespace, record):
    """The on_period callback: the record's step line and the progress line."""

    def on_period(rec) -> None:
        if record is not None:
            record.write_step({"step": rec.period, **rec.as_dict()})
        if not args.quiet:
            print(f"period {rec.period:4d}  error {rec.error:.4g}  nudge {rec.eta:.3g}  "
                  f"in range {100 * rec.in_range:.0f}%", file=sys.stderr)
    return on_period


def finish_temporal(args: argparse.Namespace, scene, cfg, result, record, extra: dict) -> int:
    """The summary (record, report, --json) and the exit status of a temporal run."""
    summary = {"scene": scene.name, **result.summary(), "error_threshold": cfg.error_threshold, **extra}
    if record is not None:
        summary["record"] = str(record.dir)
        record.write_summary(summary)
    _report(summary)
    if args.json:
        print(dumps(summary))
    return {"error-threshold": 0, "period-limit": 0, "below-range": 0}.get(result.halted, 3)


def _report(summary: dict) -> None:
    lo, hi = summary["learning_range"]
    reached = summary["halted"] == "error-threshold"
    line = (f"temporal rule: {summary['periods']} periods, error {summary['error']:.4g} after the last "
            f"period's moves ({'below' if reached else 'not below'} the threshold "
            f"{summary['error_threshold']}), halted: {summary['halted']}")
    print(line, file=sys.stderr)
    print(f"learning range of |s_C - s_F|: {lo:.3g} to {hi:.3g}; theta {summary['params']['theta']:.3g}; "
          f"{summary['samples']} length samples", file=sys.stderr)
    for problem in summary["regime_problems"]:
        print(f"outside the regime: {problem}", file=sys.stderr)
