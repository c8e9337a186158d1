"""`python -m supervisor SCENE --run RUN`: the supervisor component of a bus run, by hand.

It waits for the physics server and every edge's agent (liveliness), configures the
agents, runs the learning steps (the same phase machine and halting rules as in process)
and ends the run with a Halt on ``clnet/<run>/control``. ``clnet train SCENE --transport
zenoh`` starts it, with a router, the physics server and the agents, for you.

Exit status (as `clnet train`'s): 0 when a halting rule stopped the run, 1 when a step
failed (a barrier timed out: the message names the edges; the run record is saved first),
2 for bad arguments, 3 when the run diverged or is unlearnable, 4 when the run was halted
before this supervisor started (a latched halt: it drives nothing; ``--resume`` goes on with
the run), 130 when interrupted (SIGINT or SIGTERM: the steps so far, the summary and the
charts are kept, and the run is halted). A run that `clnet stop` ended is ``stopped``: 0,
like the operator's ``stop``, and resumable.
"""
from __future__ import annotations

import argparse
import faulthandler
import logging
import signal
import sys
import threading
import time
from typing import Optional, Sequence

from edge_agent.bus import gc_tuning, lifeline
from edge_agent.bus.zenoh_config import ConfigError, add_zenoh_arguments, config_from_args

from supervisor.cli.cmd_train import add_train_arguments


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--timeout", type=float, default=30.0,
                        help="seconds a barrier may take before the run fails (naming the silent edges)")
    parser.add_argument("--physics-timeout", type=float, default=300.0,
                        help="seconds a physics request (a relaxation) may take, restarts included")
    parser.add_argument("--retry", type=float, default=2.0,
                        help="seconds after which silent edges get the same request again")
    parser.add_argument("--start-timeout", type=float, default=60.0,
                        help="seconds to wait for the physics server and the full roster")
    parser.add_argument("--resume", action="store_true",
                        help="go on with the run recorded in --out after its supervisor stopped (crashed, killed): "
                             "from its last recorded step, appending to its record; same options as it had")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m supervisor",
                                     description="Run the clnet supervisor of one bus run.")
    add_train_arguments(parser)
    parser.add_argument("--run", required=True, help="run id (the key namespace clnet/<run>/...)")
    parser.add_argument("--log-level", default="WARNING", help="logging level (DEBUG, INFO, WARNING)")
    add_bus_arguments(parser)
    add_zenoh_arguments(parser)
    return parser


def run_supervisor(args: argparse.Namespace) -> int:
    """The supervisor of run ``args.run``: roster, configure, steps, halt, record."""
    import zenoh

    from edge_agent import protocol as p
    from edge_agent.errors import ProtocolError

    from edge_agent.bus import halt_latch
    from supervisor.runtime import bus
    from supervisor.cli import cmd_train
    from supervisor.runtime.inproc import TrainingError
    from supervisor.runtime.record import RunRecord, check_out_dir
    from supervisor.runtime.resume import go_on, resumed
    try:
        p.check_id(args.run, "--run")
        if args.resume and (not args.out or args.trials):
            raise ValueError("--resume needs the --out of the run to go on with (and a run without --trials)")
        if args.out:
            check_out_dir(args.out, args.force, args.resume)  # an earlier run's record is never truncated
        conf = config_from_args(args)
        scene, L, configs, tasks = cmd_train.prepare(args)
        if args.rule == "temporal":
            if args.resume or args.trials:
                raise ValueError("--rule temporal runs from the start, one trial: no --resume, no --trials")
            from supervisor.cli.temporal_args import temporal_config
            temporal_config(args, scene)  # a bad option: one line, exit 2, before anything starts
        record = RunRecord(args.out, replace=args.force, resume=args.resume) if args.out else None
        resume = resumed(record, cmd_train.run_options(args), scene) if args.resume else None
    except (ValueError, LookupError, ConfigError, ProtocolError) as exc:
        print(f"supervisor: {exc}", file=sys.stderr)
        return 2
    progress = cmd_train._progress(configs, quiet=args.quiet)

    stamps: list[float] = []

    def on_step(rec) -> None:
        stamps.append(time.perf_counter())
        if record is not None:
            record.write_step(rec.as_dict())
        progress(rec)

    started = time.perf_counter()
    ids = [str(int(e)) for e in scene.tunable]
    with zenoh.open(conf) as session:
        unhalting = _unhalt_until_up(session, args.run) if resume is not None else None
        latched = None if resume is not None else halt_latch.ask(session, args.run)
        if latched is not None:  # a halted run is not driven again but by a resume (the operator's decision)
            print(f"supervisor: {latched.text()}; run {args.run!r}: that run id was used before; start a new "
                  f"--run id, or go on with that run by `clnet train --resume DIR` (`python -m supervisor ... "
                  f"--resume`)", file=sys.stderr)
            if record is not None:
                record.write_summary({"scene": scene.name, "halted": "latched", "halt_message": latched.text()})
                record.close()
            return halt_latch.EXIT_HALTED
        token = session.liveliness().declare_token(p.supervisor_token(args.run))
        presence = bus.Presence(session, args.run)
        try:
            bus.check_scene(session, args.run, scene, presence, args.start_timeout)
            presence.wait_roster(ids, args.start_timeout)
            if unhalting is not None:
                unhalting.set()  # every component is up: none is waiting for the unhalt any more
            ready_s = time.perf_counter() - started
            first = configs[0]
            ftol, first_step = first.ftol, 1
            if resume is not None:
                L, first_step = resume.L, resume.first_step
                ftol = resume.ftol if resume.ftol is not None else ftol
                if resume.k is not None:  # edges that learn k go on from the recorded k too
                    from dataclasses import replace
                    scene = replace(scene, network=scene.network.with_k(resume.k))
            gc_tuning.tune()
            physics = bus.RemotePhysics(session, args.run, scene, presence, solver=first.solver, ftol=ftol,
                                        noise=first.noise, seed=first.seed, L=L,
                                        task_sets=sorted({c.task_set or scene.default_task_set for c in configs}),
                                        timeout_s=args.physics_timeout, first_step=first_step)
            transport = bus.BusTransport(session, args.run, ids, presence, args.timeout, args.retry,
                                         step_now=lambda: physics.step)
            if args.rule == "temporal":  # the same teacher as in process, its ticks over the bus
                from supervisor.cli.temporal_args import run_temporal_bus
                code = run_temporal_bus(args, scene, physics, transport, record)
                bus.publish_halt(session, args.run, 0, "the temporal run is over", presence)
                transport.close()
                physics.close()
                presence.close()
                token.undeclare()
                return code
            if resume is None:
                results = bus.run_configs_bus(physics, transport, scene, configs, args.run, on_step, tasks,
                                              cmd_train.record_start(record, args, scene=scene))
            else:
                results = [go_on(physics, transport, scene, configs[0], tasks, args.run, resume, on_step)]
        except (TrainingError, bus.RemotePhysicsError, KeyboardInterrupt) as exc:
            halted = "interrupted" if isinstance(exc, KeyboardInterrupt) else "stopped" if presence.stopped else "failed"
            why = "interrupted before the first step" if halted == "interrupted" else str(exc)
            print(f"supervisor: {why}", file=sys.stderr)
            _stop_if_interrupted(session, args.run, halted)
            if not isinstance(exc, bus.RosterIncomplete):  # the run never started: the others stay up
                bus.publish_halt(session, args.run, 0, f"{halted}: {why}", presence)
            if record is not None:
                record.write_summary({"scene": scene.name, "halted": halted, "halt_message": why})
                record.close()
            token.undeclare()
            return cmd_train.exit_status(halted)
        finally:
            if unhalting is not None:
                unhalting.set()
        summary = bus.as_stopped(cmd_train.summarise(scene.name, results, args.trials), presence)
        summary.update(wall_s=time.perf_counter() - started, startup_s=ready_s, transport="zenoh", run=args.run,
                       bus={"physics_calls": physics.calls, "messages_out": transport.messages_out,
                            "messages_in": transport.messages_in, "forgeries": transport.forgeries.count,
                            "overrides": transport.overrides,
                            "step_s": [b - a for a, b in zip(stamps, stamps[1:])]})
        print(f"supervisor: forgeries dropped: {transport.forgeries.count}; configures of someone else's "
              f"accepted: {transport.overrides}", file=sys.stderr)
        if record is not None:  # before the halt: killed after it, the record is whole (nothing to resume)
            record.write_summary(summary)
        _stop_if_interrupted(session, args.run, summary["halted"])
        halted, why = summary["halted"], summary.get("halt_message") or summary["halted"]
        bus.publish_halt(session, args.run, sum(len(r.steps) for r in results),  # "failed: ...": resumable
                         f"{halted}: {why}" if halted in p.RESUMABLE_HALTS else why, presence)
        transport.close()
        physics.close()
        presence.close()
        token.undeclare()
    if record is not None:
        record.close()
    return cmd_train.finish(summary, scene, record, args.json, summary_written=True)


def _unhalt_until_up(session, run: str, every_s: float = 0.5) -> "threading.Event":
    """A resume clears the run's latched halt: ``unhalt`` now and every ``every_s`` seconds
    (a component that starts later waits for one) until the returned event is set."""
    from supervisor.runtime.bus import publish_unhalt
    done = threading.Event()

    def repeat() -> None:
        while True:
            publish_unhalt(session, run, "resumed by the operator (clnet train --resume)")
            if done.wait(every_s):
                return
    threading.Thread(target=repeat, name="unhalt", daemon=True).start()
    return done


def _stop_if_interrupted(session, run: str, halted: str) -> None:
    """Ctrl-C / SIGTERM: the emergency stop before the halt, so every actuator stops at once
    (a move in progress included; docs/ACTUATORS.md)."""
    if halted == "interrupted":
        from supervisor.cli.cmd_stop import publish_stop
        publish_stop(session, run, 0, "supervisor interrupted")


def _interrupt(signum, frame) -> None:
    # once: the wrap-up that follows (summary, charts, halt) is not cut short by a second signal
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise KeyboardInterrupt


def main(argv: Optional[Sequence[str]] = None) -> int:
    gc_tuning.early()  # the imports of run_supervisor are start-up's bulk: collected as rarely as after it
    parser = build_parser()
    args = parser.parse_args(argv)
    from supervisor.cli.options import resolve_scene
    resolve_scene(parser, args)  # SCENE or --scene SCENE, as the other components take it
    faulthandler.register(signal.SIGUSR1)  # `kill -USR1 <pid>` prints every thread's stack
    signal.signal(signal.SIGTERM, _interrupt)  # stopped by a launcher: end like Ctrl-C, record kept
    lifeline.watch_parent()  # and so when the launcher is gone (killed): issue 22 item 4
    # the main thread waits on answers the Zenoh callback threads hand over while they decode
    # replies: switch often, so a hand-over is not held up by the default 5 ms GIL interval
    sys.setswitchinterval(0.0002)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)
    try:
        return run_supervisor(args)
    except KeyboardInterrupt:  # outside the steps (start-up, wrap-up): no traceback
        print("supervisor: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
