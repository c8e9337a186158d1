"""Start a whole bus run on this host: router, physics server, agents, supervisor.

``run_training(args)`` is ``clnet train SCENE --transport zenoh``: every component is a
separate OS process (the same entry points as by hand or in docker-compose.yml), on
127.0.0.1, the router on a port the system chooses. Progress is the supervisor's; every
process is stopped at the end, on error and on Ctrl-C (each child leads its own process
group, which is signalled by its pid: SIGTERM, then SIGKILL after a grace period).

Nothing of a run outlives it (issue 22 item 4): each child dies with the launcher even when
the launcher is SIGKILLed (edge_agent/bus/lifeline.py: the kernel's parent-death signal and a
watch of the parent's pid), a reaper process removes the run's directory after a killed
launcher (runtime/reaper.py), and the next start or resume sweeps what a whole-run kill left
(runtime/rundir.py). The router listens on a Unix socket in the run's 0700 directory, or in a
short one of its own when the temp dir's path is too long; never on TCP by surprise.

``Stack`` is the reusable part (tests, the pytest plugin and the benchmark use it).

Secured by default: ``run_training`` gives the run its own users and random passwords and
the router an ``access_control`` block, default deny, with one role per component
(``Stack.secure``; supervisor/security/policy.py, docs/SECURITY.md). The files are in the
run's work directory (mode 0600, the directory 0700).
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Optional, Sequence

from supervisor.runtime.router import READY_PREFIX, remove_sockets

GRACE_S = 3.0  # a component's SIGTERM to its SIGKILL
WRAP_UP_S = 30.0  # the supervisor's, after a Ctrl-C / SIGTERM of the run: its record, charts and halt
ONE_PER_PROCESS_UP_TO = 64  # beyond this, many agents share a process (1,000 interpreters do not fit)
# Longest edge list given on the command line; a longer one goes in a file (--edges-file):
# Linux refuses an argument over 128 KiB (E2BIG), e.g. 50,000 edge ids at 10^5 edges.
ARGV_EDGES_MAX = 16 * 1024


from edge_agent.bus import lifeline
from supervisor.errors import LaunchError
from supervisor.runtime import rundir
from supervisor.runtime.interrupts import interrupts_deferred


class Stack:
    """Processes of one bus run, each started by its entry point and stopped by its pid."""

    def __init__(self, run: str, work_dir: Optional[Path] = None, python: str = sys.executable,
                 log_level: str = "WARNING", inherit_logs: bool = False, lifeline: bool = True):
        """``lifeline``: each child dies with this process (Linux: with the thread that
        started it, so start a stack from a thread that outlives it, e.g. the main one)."""
        self.run = run
        self.own_dir = not work_dir  # made here, in the temp dir: ``remove`` deletes it
        self.work_dir = Path(work_dir) if work_dir else Path(tempfile.mkdtemp(prefix=f"{rundir.PREFIX}{run}-"))
        self.work_dir.mkdir(parents=True, exist_ok=True)
        rundir.claim(self.work_dir, own=self.own_dir)
        self.lifeline = lifeline
        self.socket: Optional[Path] = None  # the router's Unix socket, once chosen
        self.reaper: Optional[subprocess.Popen] = None
        self.state_dir = self.work_dir / "state"
        self.log_dir = self.work_dir / "logs"
        self.log_dir.mkdir(exist_ok=True)
        self.python = python
        self.log_level = log_level
        self.inherit_logs = inherit_logs
        self.endpoint: Optional[str] = None
        self.procs: dict[str, subprocess.Popen] = {}
        self._files: list[IO] = []
        self.policy = None  # a security.policy.RunPolicy once ``secure`` was called
        self.security_dir = self.work_dir / "security"
        self._client_configs: dict[str, str] = {}

    # --- security ---------------------------------------------------------------------------
    def secure(self, edges: Sequence[str] = (), groups: Sequence[Sequence[str]] = (), pool: bool = False):
        """Per-run users and roles (supervisor/security/policy.py): from now on the router is
        started with its access control and every component with its own user. Edges can be
        added later (``add_agents``), but before the router starts."""
        from supervisor.security.policy import make_policy
        self.policy = make_policy(self.run, edges, groups, pool=pool)
        return self.policy

    def add_agents(self, edges: Sequence[str], per_process: int = 1, pool: bool = False) -> None:
        """Agent roles for ``edges`` hosted ``per_process`` to a process (the groups
        ``start_agents`` makes of them; no role for an edge of a group alone), before the
        router starts."""
        if self.policy is None:
            raise LaunchError("call secure() first")
        if "router" in self.procs:
            raise LaunchError("agent roles must be added before the router starts (its access control is fixed)")
        self.policy.add_agents(edges, agent_groups(edges, per_process), pool=pool, alone=False)

    def role_config(self, role: str) -> str:
        """The client configuration file of ``role`` (written once the endpoint is known)."""
        from supervisor.security.files import private_dir, write_client
        if role not in self._client_configs:
            if self.endpoint is None:
                raise LaunchError("start the router first (or give a config file)")
            private_dir(self.security_dir)
            self._client_configs[role] = str(write_client(self.security_dir, self.policy, role, [self.endpoint]))
        return self._client_configs[role]

    def _router_config(self, listen: str) -> str:
        from supervisor.security.files import private_dir, write_router
        private_dir(self.security_dir)
        return str(write_router(self.security_dir, self.policy, [listen]))

    # --- starting ---------------------------------------------------------------------------
    def _spawn(self, name: str, argv: Sequence[str], stdout=None, show: bool = False,
               wrapper: Sequence[str] = ()) -> subprocess.Popen:
        if name in self.procs and self.procs[name].poll() is None:
            raise LaunchError(f"{name} is already running (pid {self.procs[name].pid})")
        log = None if self.inherit_logs or show else open(self.log_dir / f"{name}.log", "ab")
        if log is not None:
            self._files.append(log)
        env = {**os.environ, lifeline.PARENT_ENV: str(os.getpid())} if self.lifeline else None
        with interrupts_deferred():  # a Ctrl-C between fork and bookkeeping would orphan the child
            proc = subprocess.Popen([*wrapper, self.python, *argv], stdout=stdout if stdout is not None else log,
                                    stderr=log, stdin=subprocess.DEVNULL, start_new_session=True,
                                    cwd=os.getcwd(), env=env,
                                    preexec_fn=lifeline.die_with_parent if self.lifeline else None)
            self.procs[name] = proc
        rundir.add_child(self.work_dir, name, proc.pid)  # what a reaper or a sweep stops
        return proc

    def start_reaper(self) -> subprocess.Popen:
        """The process that removes this run's directory if this one is killed (reaper.py)."""
        self.reaper = subprocess.Popen([self.python, "-m", "supervisor.runtime.reaper", str(self.work_dir),
                                        "--parent", str(os.getpid())], stdin=subprocess.DEVNULL,
                                       start_new_session=True, cwd=os.getcwd())
        return self.reaper

    def connect_args(self, config: Optional[str] = None, role: Optional[str] = None) -> list[str]:
        if config:
            return ["--config", config]
        if self.policy is not None and role is not None:
            return ["--config", self.role_config(role)]
        if self.endpoint is None:
            raise LaunchError("start the router first (or give a config file)")
        return ["--connect", self.endpoint]

    def start_router(self, config: Optional[str] = None, wrapper: Sequence[str] = ()) -> str:
        """The router on 127.0.0.1, port 0 (or the config's endpoints); returns its endpoint.
        ``wrapper``: a command prefix that execs, e.g. ``ip netns exec NS`` (as ``start_agent``)."""
        if config is None and self.policy is not None:
            config = self._router_config("tcp/127.0.0.1:0")
        argv = ["-m", "supervisor.runtime.router"] + (["--config", config] if config else ["--listen", "tcp/127.0.0.1:0"])
        proc = self._spawn("router", argv, stdout=subprocess.PIPE, wrapper=wrapper)
        line = proc.stdout.readline().decode(errors="replace").strip()  # blocks until ready or dead
        if not line.startswith(READY_PREFIX):
            self.stop("router")
            raise LaunchError(f"router did not start: {line or 'no output'} (log: {self.log_dir / 'router.log'})")
        self.endpoint = line[len(READY_PREFIX):].split()[0]
        return self.endpoint

    def start_router_at(self, port: int) -> str:
        """The router on 127.0.0.1:``port`` without waiting for it: the other components,
        started at once, keep trying to connect until it is up (no start-up in series)."""
        return self.start_router_on(f"tcp/127.0.0.1:{int(port)}")

    def start_router_on(self, endpoint: str) -> str:
        """The router on ``endpoint`` (tcp/HOST:PORT or unixsock-stream/PATH), not waited for."""
        self.endpoint = endpoint
        where = ["--config", self._router_config(self.endpoint)] if self.policy is not None else \
            ["--listen", self.endpoint]
        self._spawn("router", ["-m", "supervisor.runtime.router", *where])
        return self.endpoint

    def set_endpoint(self, endpoint: str) -> None:
        """Where the router will listen (components may start before it: they keep trying)."""
        self.endpoint = endpoint

    def private_endpoint(self) -> str:
        """A Unix socket in the run's own directory (mode 0700): only this user (and root)
        can reach the router or take its place. If that path is too long for a socket, in a
        short 0700 directory of the run's own (rundir.socket_path); never TCP."""
        from supervisor.security.files import private_dir
        try:
            self.socket, short = rundir.socket_path(private_dir(self.security_dir))
        except rundir.RunDirError as exc:
            raise LaunchError(str(exc)) from None
        if short is not None:
            rundir.claim(short)
            rundir.add_also(self.work_dir, short)
        return f"unixsock-stream/{self.socket}"

    def start_physics(self, scene: str, size: Optional[int] = None, seed: Optional[int] = None,
                      config: Optional[str] = None, extra: Sequence[str] = (),
                      learn: Optional[str] = None, wrapper: Sequence[str] = ()) -> subprocess.Popen:
        argv = ["-m", "physics_server", "--scene", scene, "--run", self.run, "--log-level", self.log_level,
                "--state-dir", str(self.state_dir)]  # a restarted server goes on from its memory
        argv += (["--size", str(size)] if size is not None else []) + (["--seed", str(seed)] if seed is not None else [])
        argv += ["--learn", learn] if learn else []
        return self._spawn("physics", argv + self.connect_args(config, "physics") + list(extra), wrapper=wrapper)

    def start_agents(self, edges: Sequence[str], per_process: int = 1, config: Optional[str] = None,
                     extra: Sequence[str] = ()) -> list[subprocess.Popen]:
        """Agents of ``edges``: ``per_process`` independent agents per OS process."""
        return [self.start_agent(group, config=config, extra=extra) for group in chunks(edges, per_process)]

    def start_agent(self, edges: Sequence[str], config: Optional[str] = None,
                    extra: Sequence[str] = (), name: Optional[str] = None,
                    wrapper: Sequence[str] = ()) -> subprocess.Popen:
        """``wrapper``: a command prefix, e.g. ``ip netns exec NS`` (it must exec, keeping the pid)."""
        which = ["--edge", edges[0]] if len(edges) == 1 else ["--edges", ",".join(edges)]
        if len(which[1]) > ARGV_EDGES_MAX:
            which = ["--edges-file", str(self._edges_file(name or agent_name(edges), edges))]
        argv = ["-m", "edge_agent", *which, "--run", self.run, "--state-dir", str(self.state_dir),
                "--log-level", self.log_level]
        role = self.policy.agent_role(edges).user if self.policy is not None and config is None else None
        return self._spawn(name or agent_name(edges), argv + self.connect_args(config, role) + list(extra),
                           wrapper=wrapper)

    def _edges_file(self, name: str, edges: Sequence[str]) -> Path:
        folder = self.work_dir / "edges"
        folder.mkdir(exist_ok=True)
        path = folder / f"{name}.txt"
        path.write_text("\n".join(edges) + "\n", encoding="utf-8")
        return path

    def start_agent_mode(self, mode: str, name: str = "agents", config: Optional[str] = None,
                         extra: Sequence[str] = ()) -> subprocess.Popen:
        """An agent process that finds its edges itself: ``--all-of-run`` or ``--any-free-edge``."""
        if mode not in ("--all-of-run", "--any-free-edge"):
            raise LaunchError(f"agent mode must be --all-of-run or --any-free-edge, got {mode!r}")
        argv = ["-m", "edge_agent", mode, "--run", self.run, "--state-dir", str(self.state_dir),
                "--log-level", self.log_level]
        role = None
        if self.policy is not None and config is None:
            from supervisor.security.policy import AGENTS
            role = self.policy.role(AGENTS).user  # secure(..., pool=True)
        return self._spawn(name, argv + self.connect_args(config, role) + list(extra))

    def start_supervisor(self, train_argv: Sequence[str], config: Optional[str] = None,
                         extra: Sequence[str] = (), stdout=None, show: bool = False,
                         wrapper: Sequence[str] = ()) -> subprocess.Popen:
        """``show``: its stderr (progress, errors) is this process's stderr. ``wrapper``: as
        ``start_agent``'s."""
        argv = ["-m", "supervisor", *train_argv, "--run", self.run, "--log-level", self.log_level]
        return self._spawn("supervisor", argv + self.connect_args(config, "supervisor") + list(extra), stdout=stdout,
                           show=show, wrapper=wrapper)

    # --- stopping ----------------------------------------------------------------------------
    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Signal one component's process group (by its pid) and reap it."""
        proc = self.procs[name]
        if proc.poll() is None:
            _signal_group(proc, sig)
            proc.wait()

    def stop(self, name: str) -> Optional[int]:
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            _signal_group(proc, signal.SIGTERM)
            try:
                proc.wait(GRACE_S)
            except subprocess.TimeoutExpired:
                _signal_group(proc, signal.SIGKILL)
                proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
        return proc.returncode

    def stop_all(self, names: Sequence[str]) -> None:
        """``stop`` of several components, their exits overlapping: SIGTERM to each, then one
        grace period for all, SIGKILL to what is left."""
        running = [self.procs[n] for n in names if n in self.procs and self.procs[n].poll() is None]
        for proc in running:
            _signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + GRACE_S
        for proc in running:
            _wait_or_kill(proc, deadline)
        for name in names:
            self.stop(name)   # reaped already: closes its pipe

    def interrupt(self, wrap_up_s: float = WRAP_UP_S) -> None:
        """A Ctrl-C or SIGTERM of the run: every component but the router SIGTERMed at once,
        the supervisor first (it ends the run as its own Ctrl-C: record, emergency stop,
        halt; the agents stop their actuators on their own SIGTERM); SIGKILL to what is left
        after its grace: GRACE_S, the supervisor's ``wrap_up_s`` (its record and charts).
        The router stays for ``close``, so that the last messages still get out."""
        names = sorted((n for n in self.procs if n != "router"), key=lambda n: n != "supervisor")
        running = [(n, self.procs[n]) for n in names if self.procs[n].poll() is None]
        for _, proc in running:
            _signal_group(proc, signal.SIGTERM)
        start = time.monotonic()
        graces = sorted((wrap_up_s if n == "supervisor" else GRACE_S, n) for n, _ in running)
        for grace, name in graces:  # the shortest first: a stuck agent is killed at 3 s, not after the supervisor
            _wait_or_kill(self.procs[name], start + grace)

    def close(self) -> None:
        """Stop everything: agents and supervisor first, then the physics server, the router
        last, each group signalled at once and then waited for (not one exit after another);
        then the router's socket (a router killed after its grace cannot remove it itself)."""
        for group in ([n for n in self.procs if n not in ("router", "physics")], ["physics"], ["router"]):
            self.stop_all(group)
        for fh in self._files:
            fh.close()
        self._files.clear()
        if self.socket is not None:
            remove_sockets([self.socket])

    def remove(self) -> None:
        """After ``close``: delete the run's directories (the work dir if made here, the short
        socket dir) and stop the reaper, whose job is then done."""
        rundir.remove(self.work_dir)
        if self.reaper is not None and self.reaper.poll() is None:
            self.reaper.terminate()  # its own session: a Ctrl-C of ours never reached it
            _wait_or_kill(self.reaper, time.monotonic() + GRACE_S)

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def __enter__(self) -> "Stack":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        self.remove()  # a directory given by the caller stays, with its logs


def chunks(edges: Sequence[str], per_process: int) -> list[list[str]]:
    """The edges of each agent process, ``per_process`` to a process: in order, one to a
    process; many to a process in the order of their ids as strings, so that each process
    holds a range of ids, which the router's access control names by a few key expressions
    (security/policy.py, ``key_cover``: 38 and 12 for the two halves of 10^5 edges, against
    5,603 and 50,012 for the halves in numeric order)."""
    step = max(1, int(per_process))
    ordered = list(edges) if step == 1 else sorted(edges)
    return [ordered[k:k + step] for k in range(0, len(ordered), step)]


def agent_groups(edges: Sequence[str], per_process: int) -> list[list[str]]:
    """The processes of ``chunks`` that host two or more agents (a group, with batches)."""
    return [c for c in chunks(edges, per_process) if len(c) > 1]


def agent_name(edges: Sequence[str]) -> str:
    return f"agent-{edges[0]}" if len(edges) == 1 else f"agents-{edges[0]}-{edges[-1]}"


def _interrupt_run(stack: "Stack") -> int:
    """Ctrl-C / SIGTERM of a bus run: ``Stack.interrupt`` (every component signalled at once,
    none given more than WRAP_UP_S), the supervisor's report still copied to stdout; 130.
    A second Ctrl-C or SIGTERM is ignored: the clean-up is bounded and must not be cut."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    proc = stack.procs.get("supervisor")
    copier = None
    if proc is not None and proc.stdout is not None:  # read while it wraps up: a full pipe would block it
        copier = threading.Thread(target=_copy_lines, args=(proc.stdout, sys.stdout), daemon=True)
        copier.start()
    stack.interrupt()
    if copier is not None:
        copier.join(GRACE_S)  # it ended: the pipe is at its end (or held by none but the dead)
    return 130


def _copy_lines(source: IO[bytes], target: IO[str]) -> None:
    try:
        for line in source:
            target.write(line.decode(errors="replace"))
        target.flush()
    except (OSError, ValueError):  # our stdout closed (a pipe's reader gone), or the pipe closed by stop()
        pass


def _wait_or_kill(proc: subprocess.Popen, deadline: float) -> None:
    """Reap ``proc`` by ``deadline`` (monotonic), SIGKILLing its group if it is not done."""
    try:
        proc.wait(max(0.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        _signal_group(proc, signal.SIGKILL)
        proc.wait()


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)  # the child leads its own group: its pid is the group id
    except ProcessLookupError:
        pass


def train_argv(args: argparse.Namespace) -> list[str]:
    """The supervisor's command line from `clnet train`'s arguments (the same option names)."""
    argv = [str(args.scene)]
    for name in ("task", "alpha", "eta", "steps", "seed", "variant", "noise", "error_threshold", "solver",
                 "ftol", "out", "size", "learn", "alpha_k"):
        value = getattr(args, name, None)
        if value is not None:
            argv += [f"--{name.replace('_', '-')}", str(value)]
    for flag in ("no_quantize", "trials", "no_alignment", "json", "force", "quiet", "resume"):
        if getattr(args, flag, False):
            argv.append(f"--{flag.replace('_', '-')}")
    from supervisor.cli.temporal_args import temporal_argv
    # the agents' actuators (the supervisor names them in run.json), and the rule, chosen here
    # once: the agents learn it from their configure
    return argv + actuator_argv(args) + temporal_argv(args)


def actuator_argv(args: argparse.Namespace) -> list[str]:
    """The agents' ``--actuator NAME --actuator-option K=V ...`` from `clnet train`'s (checked
    by `clnet train` before anything starts)."""
    argv = ["--actuator", args.actuator] if getattr(args, "actuator", None) else []
    for pair in getattr(args, "actuator_option", None) or ():
        argv += ["--actuator-option", pair]
    if getattr(args, "stiffness_actuator", None):
        argv += ["--stiffness-actuator", args.stiffness_actuator]
    for pair in getattr(args, "stiffness_actuator_option", None) or ():
        argv += ["--stiffness-actuator-option", pair]
    if getattr(args, "max_move", None) is not None:  # the framework's limit a step (docs/ACTUATORS.md)
        argv += ["--max-move", repr(args.max_move)]
    return argv


def agent_argv(args: argparse.Namespace, learns_k: bool) -> list[str]:
    """``actuator_argv``: the same for runs that learn k (a batched process with no actuator
    chosen hosts an agent bank, which learns k as EdgeAgents do)."""
    return actuator_argv(args)


def _scene(args: argparse.Namespace):
    from physics_server.scenes import load_scene
    scene = load_scene(args.scene, size=getattr(args, "size", None), seed=getattr(args, "seed", None))
    return scene.with_learning(args.learn) if getattr(args, "learn", None) else scene


def run_training(args: argparse.Namespace) -> int:
    """`clnet train SCENE --transport zenoh`: the whole system as processes on this host.

    The router's socket is chosen and the physics server started first (then the reaper), so
    that its imports, the longest way to a ready component (bench_bus_startup.py --timeline),
    overlap with this process reading the scene for its tunable edges; a scene that cannot
    be read stops everything and exits 2 (one line: the supervisor, whose errors show here,
    starts after). The agents (light: no numpy) follow. Whatever the end (success, failure,
    SIGTERM, Ctrl-C), the run's directories are removed; a failed run's logs are kept in the
    record (OUT/logs).
    """
    sweep_abandoned()
    run = getattr(args, "run_id", None) or f"train-{os.getpid()}-{int(time.time()) % 100000}"
    work_dir = getattr(args, "work_dir", None)
    stack = Stack(run, work_dir)
    if getattr(args, "out", None):  # the agents' and the physics server's state beside the record: a resume finds it
        stack.state_dir = Path(args.out) / "state"
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    previous_int = signal.getsignal(signal.SIGINT)
    started = time.perf_counter()
    code = 1
    try:
        stack.secure()  # the supervisor's and the physics server's roles need no edge list
        stack.set_endpoint(stack.private_endpoint())
        stack.start_physics(args.scene, getattr(args, "size", None), getattr(args, "seed", None),
                            extra=getattr(args, "physics_extra", ()), learn=getattr(args, "learn", None))  # e.g. `clnet lab`'s measured network
        stack.start_reaper()  # after the physics server, the start-up's longest path (it dies with us meanwhile)
        try:
            scene = _scene(args)
            edges = [str(int(e)) for e in scene.tunable]
        except (ValueError, LookupError) as exc:
            print(f"clnet train: {exc}", file=sys.stderr)
            code = 2
            return code
        sup = stack.start_supervisor(train_argv(args), stdout=subprocess.PIPE, show=True)
        per_process = getattr(args, "agents_per_process", None) or \
            (1 if len(edges) <= ONE_PER_PROCESS_UP_TO else math.ceil(len(edges) / 2))
        stack.add_agents(edges, per_process)  # the agents' roles complete the router's access control
        endpoint = stack.start_router_on(stack.endpoint)
        stack.start_agents(edges, per_process, extra=agent_argv(args, scene.learns_k))
        watch = _watch_command(stack, args, endpoint)
        print(f"clnet: run {run}: router {endpoint}, physics server, {len(edges)} agent(s) in "
              f"{math.ceil(len(edges) / per_process)} process(es), supervisor; access control on "
              f"({len(stack.policy.roles)} users; the observer may only listen); emergency stop: clnet stop {run} "
              f"--config {stack.role_config('supervisor')}", file=sys.stderr, flush=True)
        print(f"clnet: watch it: {watch}", file=sys.stderr, flush=True)
        if getattr(args, "watch", False):
            _serve_watch(stack, args)
        for line in sup.stdout:  # the supervisor's report, as it comes
            sys.stdout.write(line.decode(errors="replace"))
        code = sup.wait()
        print(f"clnet: run {run} finished in {time.perf_counter() - started:.2f} s (exit {code})",
              file=sys.stderr, flush=True)
        _keep_watching(stack)
    except KeyboardInterrupt:
        print(f"clnet: interrupted; every process stops (the supervisor keeps the record, within {WRAP_UP_S:g} s)",
              file=sys.stderr)
        code = _interrupt_run(stack)
    except LaunchError as exc:
        print(f"clnet train: {exc}", file=sys.stderr)
        code = 1
    finally:
        stack.close()
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
        if code not in (0, 2, 130):
            _keep_logs(stack, getattr(args, "out", None))
        stack.remove()
    return code


def sweep_abandoned() -> list[Path]:
    """Remove what killed runs left in the temp dirs (rundir.sweep), saying so."""
    swept = rundir.sweep([Path(tempfile.gettempdir()), *rundir.short_bases()])
    if swept:
        print(f"clnet: removed {len(swept)} directory(ies) of killed runs: {', '.join(p.name for p in swept)}",
              file=sys.stderr)
    return swept


def _keep_logs(stack: Stack, out: Optional[str]) -> None:
    """A failed run's component logs, into its record (the work dir is about to go)."""
    if not stack.own_dir:
        print(f"clnet: logs of every component: {stack.log_dir}", file=sys.stderr)
        return
    if not out:
        print("clnet: the components' logs are not kept without a record (--out DIR keeps them)", file=sys.stderr)
        return
    target = Path(out) / "logs"
    shutil.copytree(stack.log_dir, target, dirs_exist_ok=True)
    print(f"clnet: logs of every component: {target}", file=sys.stderr)


def _watch_command(stack: "Stack", args: argparse.Namespace, endpoint: str) -> str:
    """The command that watches this run: with a record, the observer's credentials are kept
    in it (``<out>/watch/``, 0600) and the command works during and after the run; without,
    it points at the run's work directory and works while the run goes."""
    from supervisor.watch import access
    observer = stack.role_config("observer")  # in the work directory too, for as long as the run goes
    if not getattr(args, "out", None):
        return access.bus_command(stack.run, observer) + " (while it runs; --out DIR keeps it)"
    access.keep(args.out, stack.policy, endpoint, str(args.scene), getattr(args, "seed", None),
                getattr(args, "size", None))
    return access.command(args.out)


def _serve_watch(stack: "Stack", args: argparse.Namespace) -> None:
    """`clnet train --watch`: the watch of this run as one more process (stopped with the
    others); its URL on stderr."""
    if not getattr(args, "out", None):
        print("clnet: --watch needs the run's record (not --no-record)", file=sys.stderr)
        return
    proc = stack._spawn("watch", ["-m", "supervisor.cli", "watch", "--record", str(args.out)],
                        stdout=subprocess.PIPE)
    line = proc.stdout.readline().decode(errors="replace").strip()
    url = line.split()[-1] if line.startswith("clnet watch: http") else None
    print(f"clnet: the watch: {url}" if url else f"clnet: the watch did not start (log: {stack.log_dir / 'watch.log'})",
          file=sys.stderr, flush=True)


def _keep_watching(stack: "Stack") -> None:
    """`--watch`: the page of the finished run stays up until Ctrl-C (or SIGTERM)."""
    proc = stack.procs.get("watch")
    if proc is None or proc.poll() is not None:
        return
    print("clnet: the run is over; its watch stays up until Ctrl-C", file=sys.stderr, flush=True)
    try:
        proc.wait()
    except KeyboardInterrupt:
        pass


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (the system's choice)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
