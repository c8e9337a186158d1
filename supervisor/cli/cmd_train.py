"""`clnet train SCENE`: train a scene in process (the reference path) or over Zenoh.

Defaults come from the scene (alpha, eta, steps, quantum, error threshold); ``--seed``
draws the initial L as the scene says (detuned where the paper says so). Sensor noise is
off unless ``--noise SIGMA`` (or ``--noise lab``: the scene's measured lab value) is given.
``--trials`` runs the scene's list of trials one after another without resetting L (the
motion divider's four trainings). With ``--json`` stdout holds only the summary as one JSON
line (everything for people goes to stderr). The run record (steps.jsonl, summary.json,
charts) goes to ``--out DIR``, by default a new directory under ./runs (or $CLNET_RUNS_DIR);
``--no-record`` writes none. Ctrl-C (or SIGTERM) stops the run and keeps its record
(halted: interrupted); ``--resume DIR`` goes on with a run that failed, stopped or was
interrupted. Exit status: 0 when a halting rule stopped the run (converged, updates-zero
or the step limit: the report and the summary's `halted` say which; or the operator's
`stop`: halted: stopped), 1 when a step failed, 2 for bad input (arguments, scene, a
network refused up front), 3 when the run diverged or its task is unlearnable (an error
that no update moves), 130 when interrupted (143 by SIGTERM).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional, TextIO

from edge_agent.bus import gc_tuning
from edge_agent.actuators.plugins import actuator_from_args, add_actuator_arguments

from supervisor.cli import options
from supervisor.cli.temporal_args import add_temporal_arguments, run_temporal, temporal_refusal
from supervisor.runtime.record import RUN_CHARTS, RunRecord, dumps

if TYPE_CHECKING:  # the learning loop pulls in scipy: imported where a run needs it, so that
    from supervisor.runtime.inproc import RunResult, StepRecord  # `clnet --help` and the bus launcher start fast


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a scene (coupled learning)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_train_arguments(p)
    p.add_argument("--resume", metavar="DIR",
                   help="go on with the run recorded in DIR that stopped mid-run (a device fault, an operator's "
                        "stop, Ctrl-C, a crashed supervisor or host), in process or over the bus, from the L the "
                        "devices hold (its options are the record's)")
    p.add_argument("--transport", choices=options.TRANSPORTS, default="inproc",
                   help="inproc: one process (the reference path); zenoh: every component a process")
    p.add_argument("--run", dest="run_id", metavar="ID",
                   help="the bus run's id, its key space clnet/ID/... (--transport zenoh; default: a new one)")
    p.add_argument("--watch", action="store_true",
                   help="--transport zenoh: serve the run's live view (clnet watch), its URL on stderr; "
                        "it stays up after the run until Ctrl-C")
    p.set_defaults(run=run)


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """The training options, shared by `clnet train` and the bus supervisor (`python -m
    supervisor`), so that both mean the same by every name and default."""
    options.add_scene_argument(p)
    p.add_argument("--task", help="task set to train (e.g. one-output), or one task of the default set")
    p.add_argument("--alpha", type=options.positive_float, help="learning rate alpha (scene default)")
    p.add_argument("--eta", type=options.unit_interval, help="nudge eta in (0, 1] (scene default)")
    p.add_argument("--steps", type=options.positive_int, help="step limit (scene default)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the initial L draw (detuned where the scene says so) and of the sensor "
                        "noise; default 0, so every run is reproducible")
    p.add_argument("--variant", help="initial-L variant of the scene (e.g. buckle)")
    p.add_argument("--learn", choices=options.LEARNED, help="what every tunable edge learns: L (its turnbuckle, "
                   "the paper's), k (its stiffness) or both (default: the scene's, usually L)")
    p.add_argument("--alpha-k", type=options.positive_float,
                   help="the stiffness rule's rate alpha_k (scene default, else alpha)")
    p.add_argument("--noise", type=options.noise,
                   help="sensor noise sigma in scene length units, or 'lab' (default: off)")
    p.add_argument("--no-quantize", action="store_true", help="continuous turnbuckles")
    p.add_argument("--error-threshold", type=options.positive_float, help="halt when every task's error is below")
    p.add_argument("--trials", action="store_true", help="run the scene's trials in sequence, L kept")
    p.add_argument("--solver", choices=options.SOLVERS, default="auto", help="relaxation method")
    p.add_argument("--fmax", "--ftol", dest="ftol", metavar="FMAX", type=options.positive_float,
                   help="starting fmax tolerance, the largest per-node force norm (ASE's name; --ftol is the "
                        "same); calibrated per run")
    p.add_argument("--no-alignment", action="store_true",
                   help="skip the per-step adjoint solve for the alignment cosine (large networks)")
    p.add_argument("--out", metavar="DIR", help="write the run record (steps.jsonl, summary.json, charts)")
    p.add_argument("--no-record", action="store_true", help="write no run record (no default --out)")
    p.add_argument("--force", action="store_true",
                   help="replace the record of an earlier run in --out (it is never replaced otherwise)")
    p.add_argument("--size", type=options.positive_int, help="size of a generated scene (random)")
    add_actuator_arguments(p)  # the agents' actuator plug-in (docs/ACTUATORS.md); in process and over the bus
    p.add_argument("--json", action="store_true", help="last stdout line: the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar (there is none when stderr is not a terminal)")
    add_temporal_arguments(p)  # --rule and the temporal rule's options (cli/temporal_args.py)


def default_out_dir(scene: str, now: Optional[float] = None) -> Path:
    """A new directory for a run's record: <runs>/<scene>-<YYYYmmdd-HHMMSS>[-n], <runs> being
    $CLNET_RUNS_DIR or ./runs (created by the record, not here)."""
    root = Path(os.environ.get("CLNET_RUNS_DIR") or "runs")
    stem = f"{Path(str(scene)).stem}-{time.strftime('%Y%m%d-%H%M%S', time.localtime(now))}"
    path, n = root / stem, 1
    while path.exists():
        n += 1
        path = root / f"{stem}-{n}"
    return path


def operator_names(actuator, scene):
    """The operator plug-in told the scene's edge names (L1-L5 ...), unless named already."""
    if actuator is None or actuator.name != "operator" or not scene.edge_names \
            or {"names", "label"} & set(actuator.options):
        return actuator
    from edge_agent.actuators.operator import names_option
    from edge_agent.actuators.plugins import ActuatorChoice
    return ActuatorChoice.resolve("operator", {**actuator.options, "names": names_option(scene.edge_names)})


def actuator_choice(args: argparse.Namespace):
    """The agents' actuator plug-in from ``--actuator``/``--actuator-option`` (None: the
    simulated turnbuckle); ActuatorError for an unknown name or option."""
    return actuator_from_args(args)


def resume(args: argparse.Namespace) -> int:
    """`clnet train --resume DIR`: the recorded run again, with its options. A bus run: its
    run id, its agents and physics server started on their state (DIR/state), the
    supervisor going on from the record. An in-process run: its agents from the record's
    state files (DIR/agents, their devices re-read), its physics from DIR/physics.mem."""
    from supervisor.runtime.record import RUN_FILE, RecordError, check_out_dir
    path = Path(args.resume)
    try:
        check_out_dir(path, resume=True)
        start = json.loads((path / RUN_FILE).read_text(encoding="utf-8"))
    except (RecordError, OSError, ValueError) as exc:
        print(f"clnet train: {exc}", file=sys.stderr)
        return 2
    for name, value in start["options"].items():
        setattr(args, name, value)
    resumed_move_options(args, start, "clnet train")
    if not start.get("run"):
        return _resume_inproc(args, path, start)
    args.out, args.run_id, args.force, args.transport = str(path), start["run"], False, "zenoh"
    from supervisor.runtime import launcher
    return int(launcher.run_training(args) or 0)


def resumed_move_options(args: argparse.Namespace, start: dict, command: str) -> None:
    """A resume moves as the recorded run did: its ``max_move`` (a different --max-move given
    now is taken, and named in one stderr line) and its stiffness plug-in, unless given."""
    recorded, given = start.get("max_move"), getattr(args, "max_move", None)
    if given is None:
        args.max_move = recorded
    elif given != recorded:
        was = "none (the default)" if recorded is None else repr(recorded)
        print(f"{command}: --resume: --max-move {given!r} replaces the recorded {was}", file=sys.stderr)
    k_record = start.get("stiffness_actuator")
    if k_record and not getattr(args, "stiffness_actuator", None):
        args.stiffness_actuator = k_record["name"]
        args.stiffness_actuator_option = [f"{k}={v}" for k, v in k_record["options"].items()]


def resumed_choices(args: argparse.Namespace, start: dict):
    """The recorded run's actuator plug-in (limited by ``args.max_move``) and stiffness plug-in
    (None: the simulated spring); ActuatorError for a malformed record."""
    from edge_agent.actuators.plugins import ActuatorChoice, stiffness_from_args
    actuator = ActuatorChoice.from_record(start.get("actuator"))
    actuator.max_move = getattr(args, "max_move", None)
    return actuator, stiffness_from_args(args)


def _resume_inproc(args: argparse.Namespace, path: Path, start: dict) -> int:
    """An in-process record, from the step that did not finish (see ``resume``)."""
    from edge_agent.errors import EdgeAgentError
    from supervisor.errors import TrainingError
    from supervisor.runtime.journal import InProcJournal
    from supervisor.runtime.record import RecordError
    from supervisor.runtime.resume import resume_inproc
    if args.trials or "request_token" not in start:
        print(f"clnet train: --resume: the run recorded in {path} cannot be resumed in process "
              f"({'a run of trials' if args.trials else 'its run.json is of an earlier format'})", file=sys.stderr)
        return 2
    try:
        actuator, stiffness = resumed_choices(args, start)
        scene, _, configs, tasks = prepare(args)
        record = RunRecord(path, resume=True)
    except (ValueError, LookupError, EdgeAgentError, RecordError) as exc:
        print(f"clnet train: {exc}", file=sys.stderr)
        return 2
    journal = InProcJournal(path)
    progress = _progress(configs, quiet=args.quiet, asks=actuator.name == "operator")
    started = time.perf_counter()
    try:
        result = resume_inproc(scene, configs[0], tasks, record, journal, actuator, on_step=_recorder(
            record, journal, progress), stiffness=stiffness)
    except (TrainingError, EdgeAgentError, RecordError) as exc:
        print(f"clnet train: --resume: {exc}", file=sys.stderr)
        return 2
    finally:
        journal.close()
        record.close()
    summary = summarise(scene.name, [result], False)
    summary["wall_s"] = time.perf_counter() - started
    return finish(summary, scene, record, args.json)


def _recorder(record: Optional[RunRecord], journal, progress: Callable) -> Callable:
    """The Trainer's ``on_step``: the row, the physics' memory beside it (a resume goes on from
    it to the bit), the progress bar."""
    def on_step(rec: StepRecord) -> None:
        if record is not None:
            record.write_step(rec.as_dict())
        if journal is not None:
            journal.checkpoint()
        progress(rec)
    return on_step


def run(args: argparse.Namespace) -> int:
    if args.resume:
        return resume(args)
    if getattr(args, "run_id", None) is not None:
        refused = run_id_refused(args.run_id, args.transport)
        if refused:
            print(f"clnet train: {refused}", file=sys.stderr)
            return 2
    from edge_agent.errors import ActuatorError
    from edge_agent.actuators.plugins import stiffness_from_args
    try:
        actuator = actuator_choice(args)
        stiffness = stiffness_from_args(args)
    except ActuatorError as exc:  # before anything starts: one line, exit 2
        print(f"clnet train: {exc}", file=sys.stderr)
        return 2
    from supervisor.runtime.record import RecordError, check_out_dir
    if args.out is None and not args.no_record:
        args.out = str(default_out_dir(args.scene))
    try:
        if args.out:
            check_out_dir(args.out, args.force)
    except RecordError as exc:
        print(f"clnet train: {exc}", file=sys.stderr)
        return 2
    if args.rule == "temporal" and args.transport != "zenoh":
        return run_temporal(args)
    if args.rule == "temporal" and temporal_refusal(args):   # before any process starts
        print(f"clnet train: {temporal_refusal(args)}", file=sys.stderr)
        return 2
    if args.transport == "zenoh":
        return _run_zenoh(args)
    if getattr(args, "watch", False):  # an in-process run has no bus; its record is watched as it is written
        print("clnet train: --watch needs --transport zenoh (an in-process run: clnet watch --record DIR)",
              file=sys.stderr)
        return 2
    try:
        scene, L, configs, tasks = prepare(args)
    except (ValueError, LookupError) as exc:  # SceneError is a ValueError
        print(f"clnet train: {exc}", file=sys.stderr)
        return 2
    actuator = operator_names(actuator, scene)
    record = RunRecord(args.out, replace=args.force) if args.out else None
    from supervisor.runtime.journal import InProcJournal
    journal = InProcJournal(record.dir) if record is not None and not args.trials else None
    progress = _progress(configs, quiet=args.quiet, asks=getattr(actuator, "name", None) == "operator")
    on_step = _recorder(record, journal, progress)
    started = time.perf_counter()
    from physics_server.errors import NetworkError, SceneError
    terminated = _terminate_as_interrupt()
    try:
        from supervisor.runtime.inproc import run_configs
        gc_tuning.tune()
        results = run_configs(scene, configs, L, on_step, tasks=tasks, actuator=actuator,
                              on_start=record_start(record, args, actuator, journal, scene), stiffness=stiffness,
                              journal=journal)
    except (NetworkError, SceneError) as exc:  # refused before the first step (e.g. a floppy network)
        print(f"clnet train: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before the first step: nothing to keep
        print("clnet train: interrupted before the first step", file=sys.stderr)
        return 143 if terminated else 130
    finally:
        if journal is not None:
            journal.close()
        if record is not None:
            record.close()
    summary = summarise(scene.name, results, args.trials)
    summary["wall_s"] = time.perf_counter() - started
    code = finish(summary, scene, record, args.json)
    return 143 if terminated and code == 130 else code


def _terminate_as_interrupt() -> list:
    """SIGTERM ends an in-process run as Ctrl-C does (record kept; an operator's prompt ends);
    the list gets the signal, so the exit status can say 143."""
    import signal
    import threading
    got: list = []
    if threading.current_thread() is threading.main_thread():
        def on_term(signum, frame) -> None:
            got.append(signum)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: the wrap-up is not cut short
            raise KeyboardInterrupt
        signal.signal(signal.SIGTERM, on_term)
    return got


# the options that shape a run (kept in the record's run.json: a resume must be given the same)
RUN_OPTIONS = ("scene", "size", "seed", "task", "alpha", "eta", "steps", "variant", "noise", "no_quantize",
               "error_threshold", "solver", "ftol", "no_alignment", "learn", "alpha_k")


def run_options(args: argparse.Namespace) -> dict:
    return {name: getattr(args, name, None) for name in RUN_OPTIONS}


def record_start(record: Optional[RunRecord], args: argparse.Namespace, actuator=None,
                 journal=None, scene=None) -> Optional[Callable]:
    """The Trainer's ``on_start``: the record's run.json (options, the actuator plug-ins and
    their options, the move limits in force, calibration, initial evaluation, with ``scene``
    the relaxation method that runs and why), what a resume needs besides the steps; in
    process also the physics' memory (``journal``)."""
    if record is None:
        return None
    relaxation = None
    if scene is not None:
        from physics_server.solvers import method_for
        method, why = method_for(scene.network, getattr(args, "solver", None) or "auto")
        relaxation = {"method": method, "chosen_by": why}

    def on_start(out) -> None:
        bus_run = args.run if isinstance(getattr(args, "run", None), str) else None  # the bus run's id
        chosen = actuator.record() if actuator is not None else None
        if chosen is None and getattr(args, "actuator", None):  # the bus launcher's agents: from the arguments
            from edge_agent.actuators.plugins import parse_options
            chosen = {"name": args.actuator, "options": parse_options(getattr(args, "actuator_option", None) or [])}
        record.write_run({"options": run_options(args), "run": bus_run, "L_initial": out.L_initial,
                          "initial": {"errors": out.initial.errors, "costs": out.initial.costs},
                          "accuracy": out.accuracy, "request_token": out.request_token,
                          "actuator": chosen, "stiffness_actuator": _stiffness_record(args),
                          **move_limits_record(args, actuator, scene),
                          **({"relaxation": relaxation} if relaxation else {})})
        if journal is not None:
            journal.checkpoint()
    return on_start


def _stiffness_record(args: argparse.Namespace) -> Optional[dict]:
    """The stiffness plug-in and its options (None: the simulated tunable spring)."""
    name = getattr(args, "stiffness_actuator", None)
    if not name:
        return None
    from edge_agent.actuators.plugins import parse_options
    return {"name": name, "options": parse_options(getattr(args, "stiffness_actuator_option", None) or [])}


def move_limits_record(args: argparse.Namespace, actuator=None, scene=None) -> dict:
    """run.json's ``max_move`` (the --max-move given; None: none, the default in force) and
    ``limits``: where the largest move a step comes from (``source``) and, over the tunable
    edges, the range of the travel [L_min, L_max] and of the max move in force (None: not
    limited, the plain simulated turnbuckle), as the agents check them (edge_agent/core/limits.py).
    Ranges, not per edge: the scene gives every edge's travel, and 1e5 edges would make a
    run.json of megabytes."""
    given = getattr(args, "max_move", None)
    out: dict = {"max_move": given}
    if scene is None:
        return out
    import numpy as np

    from edge_agent.actuators.plugins import ActuatorChoice
    from edge_agent.core.limits import DEFAULT_FRACTION
    choice = actuator if isinstance(actuator, ActuatorChoice) else ActuatorChoice.resolve(
        getattr(args, "actuator", None), getattr(args, "actuator_option", None) or [], given)
    tunable = np.asarray(scene.tunable, dtype=np.int64)
    lo, hi = scene.network.L_min[tunable], scene.network.L_max[tunable]
    found = choice.limits(float(lo[0]), float(hi[0])) if len(tunable) else None
    source = "--max-move" if given is not None else ("none" if found is None else "default: half the travel")
    moves = None if found is None else (np.full(len(tunable), given) if given is not None else DEFAULT_FRACTION * (hi - lo))
    out["limits"] = {"source": source, "L_min": [float(lo.min()), float(lo.max())],
                     "L_max": [float(hi.min()), float(hi.max())],
                     "max_move": None if moves is None else [float(moves.min()), float(moves.max())]}
    return out


def finish(summary: dict, scene, record: Optional[RunRecord], as_json: bool, summary_written: bool = False) -> int:
    """Summary and charts into the record, the report, the exit status (shared with the bus
    supervisor, so both ends of a run look alike). A Ctrl-C while the charts are drawn
    keeps those drawn and says so in one line (exit 130)."""
    interrupted = False
    charts: tuple[list[str], Optional[str]] = ([], None)
    if record is not None:
        summary["record"] = str(record.dir)
        record.write_summary(summary)  # (again, for the bus supervisor's: now with its path)
        try:
            charts = _charts(record, scene, summary)
        except KeyboardInterrupt as exc:  # ChartsInterrupted from the drawing, or before it began
            interrupted = True
            written = [p.name for p in getattr(exc, "written", ())]
            charts = (written, f"charts interrupted (Ctrl-C): {len(written)} of {len(RUN_CHARTS)} drawn")
            print(f"clnet: interrupted while drawing the charts; kept {', '.join(written) or 'none'}", file=sys.stderr)
    _print(summary, as_json, scene, record, charts)
    return 130 if interrupted else exit_status(summary["halted"])


# How a run ended, as its exit status (README, "Exit status"). A step limit is the normal
# end of a run of fixed length (--steps N): 0, with `halted` saying which rule fired.
EXIT_STATUS = {"converged": 0, "updates-zero": 0, "step-limit": 0, "failed": 1, "diverged": 3, "unlearnable": 3,
               "interrupted": 130, "stopped": 0}  # stopped: the operator's `stop`, a clean halt


def exit_status(halted: str) -> int:
    return EXIT_STATUS.get(halted, 1)


def prepare(args: argparse.Namespace):
    """Scene, initial L, the run configs (one, or the scene's trials), the tasks (None:
    each config's task set)."""
    from physics_server.scenes import initial_L

    from supervisor.cli.cmd_scene import load_scene_noting
    from supervisor.runtime.inproc import TrainConfig
    scene = load_scene_noting(args.scene, size=args.size, seed=args.seed)
    if getattr(args, "learn", None):
        scene = scene.with_learning(args.learn)
    # load_scene has drawn the seeded start already; a variant overrides some of its lengths
    L = initial_L(scene, None, args.variant) if args.variant else None
    noise = None
    if args.noise is not None:
        noise = float(scene.defaults.get("noise", 0.0)) if args.noise == "lab" else args.noise
    common = dict(alpha=args.alpha, eta=args.eta, max_steps=args.steps, noise=noise if noise is not None else 0.0,
                  seed=args.seed, error_threshold=args.error_threshold, solver=args.solver, ftol=args.ftol,
                  diagnostics=not getattr(args, "no_alignment", False), alpha_k=getattr(args, "alpha_k", None),
                  keep_edge_history=False)  # the summary needs no step's per-edge columns (a run record has them)
    quantize = not args.no_quantize
    if args.trials:
        trials = scene.defaults.get("trials")
        if not trials:
            raise ValueError(f"scene {scene.name!r} defines no trials")
        if args.task:
            raise ValueError("--trials and --task exclude each other (each trial names its task set)")
        configs = [TrainConfig.from_scene(scene, quantize, **{**common, "alpha": args.alpha or t["alpha"],
                                                             "task_set": t["task_set"]}) for t in trials]
    else:
        task_set = args.task if args.task in scene.task_sets else None
        configs = [TrainConfig.from_scene(scene, quantize, **common, task_set=task_set)]
    return scene, L, configs, _task_filter(scene, args.task)


def _task_filter(scene, task: Optional[str]):
    """None (the config's task set), or one named task of the default set."""
    if task is None or task in scene.task_sets:
        return None
    names = [t.name for t in scene.tasks()]
    if task not in names:
        raise ValueError(f"--task {task!r}: neither a task set ({', '.join(scene.task_sets)}) nor a task "
                         f"of the default set ({', '.join(names)})")
    return [scene.task(task)]


def summarise(scene_name: str, results: list[RunResult], trials: bool) -> dict:
    """One summary; for trials the first trial's start, the last one's end and each trial."""
    from supervisor.studies.stability import diagnose
    from supervisor.cli.report import reached_threshold
    parts = [r.summary(scene_name) for r in results]
    for part, result in zip(parts, results):
        # what went wrong, named (quantisation stall, overshoot, spikes, a buckled edge ...)
        part["findings"] = [f.as_dict() for f in diagnose(result)]
        part["error_last_step"] = _last_errors(result)  # in the last step's free state, before its update
        part["reached_threshold"] = reached_threshold(part)
    if not trials:
        return parts[0]
    first, last = parts[0], parts[-1]
    out = dict(last)
    out.update(alpha=[p["alpha"] for p in parts], steps=sum(p["steps"] for p in parts),
               task_set=[p["task_set"] for p in parts],
               error_initial=first["error_initial"], cost_initial=first["cost_initial"],
               L_initial=first["L_initial"], trials=parts,
               findings=[f for p in parts for f in p["findings"]],
               halted="failed" if any(p["halted"] == "failed" for p in parts) else last["halted"])
    return out


def _last_errors(result: RunResult) -> dict:
    """Every task's latest measured error at the last step (a StepRecord, or a resumed row)."""
    if not result.steps:
        return {}
    last = result.steps[-1]
    return dict(last["errors"] if isinstance(last, dict) else last.errors)


def _progress(configs, quiet: bool, asks: bool = False) -> Callable[[StepRecord], None]:
    """A step's progress for people: a bar on a terminal (stderr), nothing otherwise; a line a
    step where a person is asked questions on the terminal too (``asks``)."""
    from supervisor.cli.progress import Progress
    bar = Progress(sum(c.max_steps for c in configs), "training ", quiet=quiet, whole_lines=asks)

    def show(rec: StepRecord) -> None:
        bar.update(rec.step, f"task {rec.task}: error {rec.error:.3g}, cost {rec.contrast:.3g}"
                   + (f", halted: {rec.halted}" if rec.halted else ""))
        if rec.halted:
            bar.close()
    return show


CHARTS_ENV = "CLNET_CHARTS"  # "0": a record without charts (each takes a second or more to draw)


def _charts(record: RunRecord, scene, summary: dict) -> tuple[list[str], Optional[str]]:
    """The record's charts (names written) and a note when there are none to write."""
    from supervisor.cli.report import energy_unit, length_unit
    from supervisor.studies import plots
    if not record.steps:
        return [], None
    if os.environ.get(CHARTS_ENV) == "0":  # (clnet.train without a record: no one would open them)
        return [], f"no charts ({CHARTS_ENV}=0)"
    if not plots.available():
        return [], "no charts: matplotlib is not installed (pip install 'clnet[plot]')"
    names = {i: n for n, i in scene.edge_names.items()}
    labels = [names.get(e, f"edge {e}") for e in summary["tunable"]]
    written = plots.plot_run(record.rows(), record.dir, title=scene.name, edge_labels=labels,
                             unit=length_unit(scene).strip(), threshold=summary.get("error_threshold"),
                             final=summary, named=[i for i, e in enumerate(summary["tunable"]) if e in names],
                             energy_unit=energy_unit(scene))
    order = ("error.png", "L.png", "cost.png")
    return sorted((p.name for p in written), key=lambda n: order.index(n) if n in order else len(order)), None


def _print(summary: dict, as_json: bool, scene=None, record: Optional[RunRecord] = None,
           charts: tuple[list[str], Optional[str]] = ([], None)) -> None:
    """The report for people (stderr when stdout is for the JSON line), then the JSON."""
    from supervisor.cli import report
    out: TextIO = sys.stderr if as_json else sys.stdout
    lines = report.run_lines(summary, report.length_unit(scene))
    if summary.get("signal_accuracy"):
        acc = summary["signal_accuracy"]
        lines.append(f"  relaxation ftol {acc['ftol']:.1e}: learning signal error ~{acc['abs_error']:.1e} "
                     f"(relative {acc['rel_error']:.1e})")
    lines += report.learned_lines(summary, learned_words(scene, summary))
    failed = summary.get("failed_step")
    if failed:  # the record follows the hardware: where the step that did not finish left the devices
        left = ", ".join(failed["not_moved"] + failed["unknown"]) or "none"
        lines.append(f"  step {failed['step']} left part-way: edges moved {', '.join(failed['completed']) or 'none'}, "
                     f"not moved {left}; `clnet train --resume DIR` goes on from where the devices are")
    lines += report.record_line(record.dir if record is not None else None, summary["halted"], *charts)
    for line in lines:
        print(line, file=out)
    if as_json:
        print(dumps(summary))


def _stiffness_words(summary: dict) -> str:
    k0, k1 = summary["k_initial"], summary["k_final"]
    change = [b / a for a, b in zip(k0, k1) if a > 0]
    text = (f"stiffnesses {', '.join(f'{v:.4g}' for v in k1)}" if len(k1) <= 6 else
            f"{len(k1)} stiffnesses in [{min(k1):.4g}, {max(k1):.4g}]")
    return f"{text} (from {min(k0):.4g}-{max(k0):.4g}; each changed by a factor {min(change):.3g}-{max(change):.3g})"


def learned_words(scene, summary: dict) -> list[str]:
    """What was learned, as a physicist checks it: the scene's goal (pairs of turnbuckles
    that should end equal), in its length unit."""
    if summary.get("k_final"):  # the goal speaks of turnbuckles: say how the stiffnesses moved
        return [_stiffness_words(summary)]
    goal = getattr(scene, "goal", None) or {}
    if not goal.get("equal") or "L_final" not in summary:
        return [goal["description"]] if goal.get("description") and "L_final" in summary else []
    L = dict(zip(summary["tunable"], summary["L_final"]))
    names = {i: n for n, i in getattr(scene, "edge_names", {}).items()}
    from supervisor.cli.report import length_unit
    unit = length_unit(scene)  # "cm"; not "1" (no unit)
    parts = [f"{names.get(a, f'edge {a}')} = {names.get(b, f'edge {b}')} to {abs(L[a] - L[b]):.2g}{unit}"
             for a, b in goal["equal"] if a in L and b in L]
    return [", ".join(parts) + f" ({goal.get('description', 'the goal')})"] if parts else []


def run_id_refused(run_id: str, transport: str) -> Optional[str]:
    """Why ``--run ID`` cannot be used (None: it can): it names a bus run's keys."""
    from edge_agent.errors import ProtocolError
    from edge_agent.protocol import check_id
    if transport != "zenoh":
        return "--run names a bus run (its keys clnet/ID/...): add --transport zenoh"
    try:
        check_id(run_id, "--run")
    except ProtocolError as exc:
        return str(exc)
    return None


def _run_zenoh(args: argparse.Namespace) -> int:
    from supervisor.runtime import launcher
    return int(launcher.run_training(args) or 0)
