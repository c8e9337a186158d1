"""`clnet lab SCENE`: train a real network at the bench (or rehearse it on a simulated one).

The same agents (by default the `operator` actuator: a person turns the turnbuckles by
half-turns, told how many), the same supervisor and learning loop, and a measured network
(physics_server/lab) in place of the simulation: for each phase the terminal says what to
hold (the inputs; in the clamped phase also the outputs, at x_C = x_F + eta (x_D - x_F)
from the measured free positions, as scene coordinates and as distances from the frame's
rails), the person sets the stoppers and takes a photo, the marker tracker
(physics_server.camera) measures the node positions, and each agent gets its free and
clamped length from them. `--bench typed` asks for the node positions instead of a photo.
Every measurement's frame and fitted markers are kept in <out>/lab/ beside the usual run
record (steps.jsonl, summary.json).

`--rehearse` runs the whole loop against a simulated bench (a simulated network whose
turnbuckles are the operator agents', photographed with the lab's nuisances and tracked),
with scripted operators that do as they are told; by default over the bus (router, the
measured physics server, one process per agent, the supervisor: `--transport zenoh`), or in
this process with `--transport inproc`. `--lab-option fault=N:extra` makes frame N bad.
`--rule temporal` (rehearsal, over the bus or in process): each tick of the teacher's sawtooth
is a frame and the edges move continuous turnbuckles (docs/TEMPORAL.md, "At a bench").

`--resume DIR` goes on with a lab run that failed, was stopped or interrupted: the turns its
last step left undone are asked again, then the next step (docs/ACTUATORS.md, "Journal and
resume").

With --json the last stdout line is the summary, as `clnet train --json`. Exit status as
`clnet train`: 0 when a halting rule stopped the run (converged, updates-zero, step limit),
1 when a step failed (a frame that cannot be tracked fails its phase, naming the frame and
the problem), 2 for bad arguments, 3 when the run diverged, 130 when interrupted.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

from supervisor.cli.cmd_train import add_train_arguments

ANSWER_LINES = 4096  # a scripted operator's answers: Enter, "done as told", for every question


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("lab", help="train a network at the bench (camera, operator), or rehearse it",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_train_arguments(p)
    p.add_argument("--rehearse", action="store_true",
                   help="a simulated bench and scripted operators instead of the table and a person")
    p.add_argument("--transport", choices=("inproc", "zenoh"),
                   help="inproc (default at the bench: one terminal) or zenoh (default with --rehearse)")
    p.add_argument("--bench", choices=("camera", "typed"), default="camera",
                   help="camera: a photo per phase (default); typed: node positions typed in")
    p.add_argument("--camera", default="folder",
                   help="camera plug-in (group clnet.cameras): folder (default: photo files) or opencv (a device)")
    p.add_argument("--camera-option", metavar="KEY=VALUE", action="append", default=[],
                   help="camera plug-in option, e.g. device=0 for opencv")
    p.add_argument("--photos", metavar="DIR", help="where the camera's photos appear: Enter takes the newest")
    p.add_argument("--hold-tolerance", metavar="MULTIPLE", type=float,
                   help="a photo whose held nodes are farther than MULTIPLE x the tracker's precision from their "
                        "command is taken again (default and precision: docs/LAB.md)")
    p.add_argument("--calibration", metavar="FILE", help="the camera's calibration (default: found in each photo)")
    p.add_argument("--no-joints", action="store_true", help="markers on the nodes only (no joint markers)")
    p.add_argument("--threshold", type=float, default=100, help="red - green threshold of the tracker (100)")
    p.add_argument("--retries", type=int, default=2, help="photos that cannot be tracked, taken again (2)")
    p.add_argument("--terminal", default="tty", help="the person's terminal: tty (default) or stdio")
    p.add_argument("--resume", metavar="DIR",
                   help="go on with the lab run recorded in DIR that stopped (a device fault, the operator's stop, "
                        "Ctrl-C): the turns its last step left undone are asked again, then the next step; the "
                        "run's options are the record's, the bench's (--photos, --calibration ...) this command's")
    p.add_argument("--lab-option", metavar="KEY=VALUE", action="append", default=[],
                   help="rehearsal bench option (size=WxH, rotation=DEG, fault=N:extra|missing, slip=LENGTH, "
                        "joints=no)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from edge_agent.errors import ActuatorError
    from physics_server.lab.hosting import rehearsal_options
    from supervisor.cli import cmd_train
    from supervisor.runtime.record import RecordError, check_out_dir
    if args.resume:
        return _resume(args)
    transport = args.transport or ("zenoh" if args.rehearse else "inproc")
    args.no_alignment = True  # no model state at the bench to take a gradient at
    try:
        if transport == "zenoh" and not args.rehearse:
            raise ValueError("a person's bench runs in this process (one terminal): drop --transport zenoh, "
                             "or rehearse with --rehearse")
        if args.no_joints and "joints=no" not in args.lab_option:
            args.lab_option.append("joints=no")
        rehearsal_options(args.lab_option)
        unit = _length_unit(args)  # a bad scene file: one line, exit 2, before anything starts
        if args.out is None and not args.no_record:
            args.out = str(cmd_train.default_out_dir(args.scene))
        if args.out:
            check_out_dir(args.out, args.force)
        if args.rule == "temporal":  # its own loop: supervisor/cli/lab_temporal.py
            from supervisor.cli.lab_temporal import refusal, run_lab_temporal
            why = refusal(args, transport)
            if why:
                raise ValueError(why)
            if transport == "zenoh":   # the physics server hosts the bench; its agents are processes
                args.no_quantize = True
                return _run_bus(args, str(Path(args.out) / "lab") if args.out else None)
            return run_lab_temporal(args, str(Path(args.out) / "lab") if args.out else None)
    except (ValueError, RecordError) as exc:
        print(f"clnet lab: {exc}", file=sys.stderr)
        return 2
    scripted = tempfile.mkdtemp(prefix="clnet-lab-") if args.rehearse else None
    try:
        if args.actuator is None and not args.actuator_option:
            args.actuator, args.actuator_option = "operator", _operator_options(args, unit, scripted)
        try:
            actuator = cmd_train.actuator_choice(args)
        except ActuatorError as exc:
            print(f"clnet lab: {exc}", file=sys.stderr)
            return 2
        lab_dir = str(Path(args.out) / "lab") if args.out else None
        if transport == "zenoh":
            return _run_bus(args, lab_dir)
        return _run_inproc(args, actuator, lab_dir)
    finally:
        if scripted is not None:
            shutil.rmtree(scripted, ignore_errors=True)


def _length_unit(args) -> str:
    from physics_server.scenes import load_scene
    return str(load_scene(args.scene, size=args.size, seed=args.seed).units.get("length", ""))


def _operator_options(args, unit: str, scripted: Optional[str]) -> list[str]:
    from edge_agent.actuators.operator import names_option
    from physics_server.scenes import load_scene
    scene = load_scene(args.scene, size=args.size, seed=args.seed)
    opts = [f"unit={unit}"] if unit and unit != "1" else []
    if scene.edge_names:  # the operator is told the scene's names (L1-L5), not the edge ids
        opts.append(f"names={names_option(scene.edge_names)}")
    if scripted is None:
        return opts + [f"terminal={args.terminal}"]
    answers = Path(scripted) / "answers.txt"
    answers.write_text("\n" * ANSWER_LINES)  # Enter to every question: turned exactly as told
    return opts + [f"answers={answers}"]


# ------------------------------------------------------------------ over the bus (rehearsal)
def _run_bus(args: argparse.Namespace, lab_dir: Optional[str]) -> int:
    from supervisor.runtime import launcher
    args.physics_extra = ["--lab", "rehearsal", *(["--lab-dir", lab_dir] if lab_dir else []),
                          *[f"--lab-option={o}" for o in args.lab_option]]
    code = int(launcher.run_training(args) or 0)
    if lab_dir:
        _say_lab(lab_dir)
    return code


# ------------------------------------------------------------------ in this process
def _run_inproc(args: argparse.Namespace, actuator, lab_dir: Optional[str]) -> int:
    from physics_server.errors import PhysicsError
    from physics_server.lab import MeasuredService
    from supervisor.cli import cmd_train
    from supervisor.runtime.bus import RemotePhysicsError
    from supervisor.runtime.inproc import InProcTransport, make_agents, run_trials
    from supervisor.runtime.journal import InProcJournal
    from supervisor.runtime.record import RunRecord
    try:
        scene, L, configs, tasks = cmd_train.prepare(args)
        bench = _bench(args, scene)
        run_id = configs[0].run
        service = MeasuredService(run_id, scene, bench, lab_dir)
    except (ValueError, LookupError, PhysicsError) as exc:
        print(f"clnet lab: {exc}", file=sys.stderr)
        return 2
    record = RunRecord(args.out, replace=args.force) if args.out else None
    journal = InProcJournal(record.dir) if record is not None and not args.trials else None
    progress = cmd_train._progress(configs, quiet=args.quiet, asks=not args.rehearse)  # prompts share the terminal
    on_step = cmd_train._recorder(record, journal, progress)
    started = time.perf_counter()
    try:
        physics = _physics(service, scene, configs, L)
        agents = make_agents(run_id, physics.tunable, actuator)
        results = run_trials(physics, Reporting(InProcTransport(agents, journal), service), scene, configs, run_id,
                             on_step, tasks, cmd_train.record_start(record, args, actuator, journal))
    except RemotePhysicsError as exc:  # the setup itself failed
        print(f"clnet lab: {exc}", file=sys.stderr)
        if record is not None:
            record.close()
        return 1
    except KeyboardInterrupt:
        print("clnet lab: interrupted before the first step", file=sys.stderr)
        if record is not None:
            record.close()
        return 130
    finally:
        if journal is not None:
            journal.close()
    if record is not None:
        record.close()
    summary = cmd_train.summarise(scene.name, results, args.trials)
    summary["wall_s"] = time.perf_counter() - started
    if lab_dir:
        _say_lab(lab_dir)
    return cmd_train.finish(summary, scene, record, args.json)


def _physics(service, scene, configs, L):
    """The measured network as the Trainer's physics port, through a loopback session."""
    from supervisor.runtime.bus import RemotePhysics
    first = configs[0]
    return RemotePhysics(Loopback(service), service.run, scene, None, solver=first.solver, ftol=first.ftol,
                         noise=0.0, seed=first.seed, L=L,
                         task_sets=sorted({c.task_set or scene.default_task_set for c in configs}))


def _resume(args: argparse.Namespace) -> int:
    """`clnet lab --resume DIR`: the agents from the record's state files (each operator asked
    where the turnbuckle is: the device is the truth), the turns the failed step left undone
    asked again with that step's lengths (a step measured again would give other ones), then
    the run goes on from the next step, from the L the devices hold."""
    from dataclasses import replace

    from edge_agent.errors import EdgeAgentError
    from physics_server.errors import PhysicsError
    from physics_server.lab import MeasuredService
    from supervisor.cli import cmd_train
    from supervisor.errors import TrainingError
    from supervisor.runtime.bus import RemotePhysicsError
    from supervisor.runtime.inproc import InProcTransport
    from supervisor.runtime.journal import InProcJournal, load_agents
    from supervisor.runtime.record import RecordError, RunRecord, check_out_dir, read_summary
    from supervisor.runtime.resume import go_on, resumed, retry_undone
    path = Path(args.resume)
    try:
        check_out_dir(path, resume=True)
        start = json.loads((path / "run.json").read_text(encoding="utf-8"))
        for name, value in start["options"].items():
            setattr(args, name, value)
        if args.trials:
            raise ValueError("a run of trials cannot be resumed")
        scene, _, configs, tasks = cmd_train.prepare(args)
        cmd_train.resumed_move_options(args, start, "clnet lab")  # the recorded --max-move, unless given
        actuator, _ = cmd_train.resumed_choices(args, start)
        record = RunRecord(path, resume=True)
    except (ValueError, LookupError, OSError, EdgeAgentError, RecordError) as exc:
        print(f"clnet lab: --resume: {exc}", file=sys.stderr)
        return 2
    failed = (read_summary(path) or {}).get("failed_step")
    journal = InProcJournal(path)
    progress = cmd_train._progress(configs, quiet=args.quiet, asks=not args.rehearse)
    started = time.perf_counter()
    try:
        state = resumed(record, start["options"], scene)
        run_id = configs[0].run
        agents = load_agents(path, run_id, [str(int(e)) for e in scene.tunable], actuator)
        transport = InProcTransport(agents, journal)
        if failed:  # its moves done, the step is complete: the run goes on after it
            retry_undone(agents, failed, run_id, state.request_token)
            L = [float(x) for x in scene.network.L]
            for e, agent in agents.items():
                L[int(e)] = float(agent.L)
            state = replace(state, L=L, first_step=int(failed["step"]) + 1)
        service = MeasuredService(run_id, scene, _bench(args, scene), str(path / "lab"))
        physics = _physics(service, scene, configs, state.L)
        result = go_on(physics, Reporting(transport, service), scene, configs[0], tasks, run_id, state,
                       cmd_train._recorder(record, journal, progress))
    except (TrainingError, EdgeAgentError, PhysicsError, RemotePhysicsError) as exc:
        print(f"clnet lab: --resume: {exc}", file=sys.stderr)
        return 1
    finally:
        journal.close()
        record.close()
    summary = cmd_train.summarise(scene.name, [result], False)
    summary["wall_s"] = time.perf_counter() - started
    _say_lab(str(path / "lab"))
    return cmd_train.finish(summary, scene, record, args.json)


def _bench(args: argparse.Namespace, scene):
    from physics_server.camera import read_calibration
    from physics_server.lab import CameraBench, RehearsalBench, TypedBench
    from physics_server.lab.hosting import rehearsal_options
    if args.rehearse:
        return RehearsalBench(scene, seed=args.seed, **rehearsal_options(args.lab_option))
    from edge_agent.actuators.operator import Terminal
    ask = Terminal.get(args.terminal)  # the operator agents' terminal too: one question at a time

    def tell(line: str) -> None:
        print(line, file=sys.stderr, flush=True)
    if args.bench == "typed":
        return TypedBench(scene, ask, tell)
    from physics_server.lab.trust import HOLD_MULTIPLE
    calibration = read_calibration(args.calibration) if args.calibration else None
    multiple = HOLD_MULTIPLE if args.hold_tolerance is None else args.hold_tolerance
    return CameraBench(scene, _camera(args, ask, tell), tell, calibration=calibration, joints=not args.no_joints,
                       threshold=args.threshold, retries=args.retries, hold_multiple=multiple)


def _camera(args: argparse.Namespace, ask, tell):
    """The capture of the chosen camera plug-in (--photos is the folder camera's photos=DIR)."""
    from physics_server.lab.cameras import load_camera, parse_options
    options = parse_options(args.camera_option)
    if args.photos:
        options.setdefault("photos", args.photos)
    return load_camera(args.camera, options, ask, tell)


class Loopback:
    """A session for ``RemotePhysics`` whose queriers call a physics service in this
    process: the same requests and answers as over the bus, as bytes, without a bus."""

    def __init__(self, service) -> None:
        self.service = service

    def declare_querier(self, key: str, **_options) -> "_Querier":
        return _Querier(self.service)


class _Querier:
    def __init__(self, service) -> None:
        self.service = service

    def get(self, payload: bytes):
        from edge_agent import protocol as p
        from physics_server.service import AwaitReports
        request = p.decode(bytes(payload), run=self.service.run, max_bytes=p.MAX_BULK_BYTES)
        outcome = self.service.handle(request)
        if isinstance(outcome, AwaitReports):  # every report is in (Reporting): the supervisor's L are theirs
            outcome = self.service.resume(give_up=True)
        wire = outcome.answer.to_wire()
        return [SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: wire)))]

    def undeclare(self) -> None:
        pass


class Reporting:
    """The in-process transport, with the agents' replies also given to the physics service
    (as the physics server hears them on the bus)."""

    def __init__(self, inner, service) -> None:
        self.inner, self.service = inner, service

    @property
    def partial(self):
        """The replies of the exchange under way (what a Ctrl-C in the middle leaves)."""
        return self.inner.partial

    def exchange(self, messages, resend=None):
        replies = self.inner.exchange(messages, resend)
        for reply in replies:
            self.service.report(reply)
        return replies


def _say_lab(lab_dir: str) -> None:
    """One line for people: how many measurements, where, and (rehearsal) the tracker's error."""
    from physics_server.lab.record import LINES, tracker_error
    path = Path(lab_dir) / LINES
    if not path.exists():
        return
    lines = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    err = tracker_error(lines)
    tail = f"; tracker error against the rehearsal's truth: max {err['max']:.3g}, rms {err['rms']:.3g}" \
        if err else ""
    print(f"  lab: {len(lines)} measurement(s), frames and markers in {lab_dir}{tail}", file=sys.stderr)
