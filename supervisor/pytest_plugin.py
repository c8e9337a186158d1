"""pytest plugin (entry point ``pytest11``): fixtures that run a clnet stack on one host.

- ``clnet_router``: one Zenoh router for the test session (127.0.0.1, a port the system
  chooses, multicast scouting off); its endpoint string.
- ``clnet_run``: a factory ``clnet_run(scene, own_edges=(), **train_options) -> BusRun``
  that starts the physics server, the supervisor and built-in agents for every tunable
  edge not in ``own_edges``, on the shared router, in a fresh run namespace. The edges in
  ``own_edges`` are yours: start your agent (any language) with ``run.endpoint`` and
  ``run.run``; the supervisor waits for it (``start_timeout``). ``run.wait()`` returns the
  supervisor's exit status and summary. Every process is stopped by pid at teardown.
  ``actuator="NAME", actuator_options={"KEY": "VALUE"}`` (or ``["KEY=VALUE", ...]``) gives
  every built-in agent that actuator plug-in (entry point group ``clnet.actuators``, e.g.
  of a package of yours installed beside clnet); ``run.agent_argv`` carries it too.
  ``secure=True``: the run gets its own router with per-run users and access control
  (the default of ``clnet train --transport zenoh``, docs/SECURITY.md) instead of the
  shared open one; start your agent of edge E with ``--config run.config_file("agent-E")``
  (``run.zenoh_config("E")`` in Python); ``run.config_file("observer")`` only listens.
- ``inproc_summary(scene, actuator=..., actuator_options=..., **train_options)``: the
  in-process reference run, with the same actuator if given.

Example::

    def test_my_agent(clnet_run):
        run = clnet_run("symmetry-sim", own_edges=["0"], steps=5, seed=1)
        start_my_agent(edge="0", run=run.run, connect=run.endpoint)
        result = run.wait()
        assert result.returncode == 0 and result.summary["steps"] == 5

    def test_my_actuator(clnet_run):  # a plug-in "myact" registered by your package
        run = clnet_run("symmetry-sim", steps=5, no_quantize=True, actuator="myact",
                        actuator_options={"speed": "3"})
        assert run.wait().returncode == 0
"""
from __future__ import annotations

import itertools
import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import pytest

_counter = itertools.count(1)


@dataclass
class RunResult:
    returncode: int
    summary: Optional[dict]
    stdout: str


class BusRun:
    """A running bus run (physics server, supervisor, agents) on a shared router."""

    def __init__(self, stack, scene: str, edges: Sequence[str], own_edges: Sequence[str],
                 actuator_argv: Sequence[str] = ()):
        self.stack = stack
        self.scene = scene
        self.edges = list(edges)
        self.own_edges = list(own_edges)
        self.actuator_argv = list(actuator_argv)  # --actuator NAME --actuator-option K=V ... (or none)

    @property
    def run(self) -> str:
        return self.stack.run

    @property
    def endpoint(self) -> str:
        return self.stack.endpoint

    @property
    def out_dir(self) -> Path:
        return self.stack.work_dir / "out"

    @property
    def secure(self) -> bool:
        return self.stack.policy is not None

    def config_file(self, role: str) -> Optional[str]:
        """A secured run's client file of ``role`` (``agent-<edge>``, ``observer``, ...); None
        on the shared open router."""
        return self.stack.role_config(role) if self.secure else None

    def zenoh_config(self, edge: Optional[str] = None):
        """A client config for your own agent (of ``edge`` on a secured run; without an edge
        there, the observer's): the router's endpoint, no scouting."""
        import zenoh

        from edge_agent.bus.zenoh_config import zenoh_config
        if self.secure:
            return zenoh.Config.from_file(self.config_file(f"agent-{edge}" if edge is not None else "observer"))
        return zenoh_config(connect=[self.endpoint])

    def agent_argv(self, edges: Sequence[str]) -> list[str]:
        """The command line of a built-in agent for ``edges`` (for restarts in tests)."""
        which = ["--edge", edges[0]] if len(edges) == 1 else ["--edges", ",".join(edges)]
        where = ["--config", self.config_file(self.stack.policy.agent_role(edges).user)] if self.secure else \
            ["--connect", self.endpoint]
        return ["-m", "edge_agent", *which, "--run", self.run, *where,
                "--state-dir", str(self.stack.state_dir), *self.actuator_argv]

    def wait(self, timeout: float = 120.0) -> RunResult:
        sup = self.stack.procs["supervisor"]
        out, _ = sup.communicate(timeout=timeout)
        text = out.decode(errors="replace") if out else ""
        lines = [line for line in text.splitlines() if line.startswith("{")]
        summary = json.loads(lines[-1]) if lines else None
        return RunResult(sup.returncode, summary, text)


ActuatorOptions = Union[Mapping[str, Any], Sequence[str], None]


def _actuator_pairs(options: ActuatorOptions) -> list[str]:
    if options is None:
        return []
    if isinstance(options, Mapping):
        return [f"{k}={v}" for k, v in options.items()]
    return [str(o) for o in options]


def actuator_argv(actuator: Optional[str], options: ActuatorOptions = None) -> list[str]:
    """``--actuator NAME --actuator-option K=V ...`` for an agent's command line; the name is
    checked here (an unknown one fails the test at once, naming the installed ones)."""
    from edge_agent.actuators.plugins import ActuatorChoice
    if actuator is None and not options:
        return []
    return ActuatorChoice.resolve(actuator, _actuator_pairs(options)).argv() or ["--actuator", str(actuator)]


def inproc_summary(scene: str, actuator: Optional[str] = None, actuator_options: ActuatorOptions = None,
                   **options: Any) -> dict:
    """The in-process reference run with `clnet train`'s options (and the agents' actuator
    plug-in, if given): its summary (L_final, ...)."""
    import argparse

    from edge_agent.actuators.plugins import ActuatorChoice

    from supervisor.cli import cmd_train
    from supervisor.runtime.inproc import run_configs
    args = argparse.Namespace(scene=scene, task=None, alpha=None, eta=None, steps=None, seed=None, variant=None,
                              noise=None, no_quantize=False, error_threshold=None, trials=False, solver="auto",
                              ftol=None, size=None, learn=None, alpha_k=None)
    for name, value in options.items():
        setattr(args, name, value)
    sc, L, configs, tasks = cmd_train.prepare(args)
    choice = None if actuator is None and not actuator_options else \
        ActuatorChoice.resolve(actuator, _actuator_pairs(actuator_options))
    return cmd_train.summarise(sc.name, run_configs(sc, configs, L, tasks=tasks, actuator=choice), args.trials)


def _run_id(prefix: str = "t") -> str:
    return f"{prefix}{os.getpid()}-{next(_counter)}"


@pytest.fixture(scope="session")
def clnet_router(tmp_path_factory):
    """A Zenoh router for the whole test session; yields its endpoint."""
    from supervisor.runtime.launcher import Stack
    stack = Stack("router", tmp_path_factory.mktemp("clnet-router"))
    try:
        yield stack.start_router()
    finally:
        stack.close()


@pytest.fixture
def clnet_run(clnet_router, tmp_path):
    """Factory of bus runs on the shared router (see the module docstring)."""
    from physics_server.scenes import load_scene
    from supervisor.runtime.launcher import Stack
    stacks = []

    def make(scene: str, own_edges: Sequence[str] = (), per_process: int = 1, start_agents: bool = True,
             timeout: float = 30.0, retry: float = 2.0, start_timeout: float = 30.0,
             supervisor_extra: Sequence[str] = (), actuator: Optional[str] = None,
             actuator_options: ActuatorOptions = None, secure: bool = False, agent_extra: Sequence[str] = (),
             **train: Any) -> BusRun:
        """``agent_extra``: more options of every agent's command line (e.g. --stiffness-actuator)."""
        act_argv = actuator_argv(actuator, actuator_options) + list(agent_extra)
        run = _run_id(train.pop("run_prefix", "t"))
        stack = Stack(run, tmp_path / run)
        stacks.append(stack)
        seed, size = train.get("seed"), train.get("size")
        loaded = load_scene(scene, size=size, seed=seed)
        edges = [str(int(e)) for e in loaded.tunable]
        if secure:  # its own router: the access control names this run's edges
            from supervisor.runtime.launcher import agent_groups
            stack.secure(edges, agent_groups([e for e in edges if e not in set(own_edges)], per_process))
            stack.start_router()
        else:
            stack.endpoint = clnet_router
        stack.start_physics(scene, size, seed, learn=train.get("learn"))
        if start_agents:
            stack.start_agents([e for e in edges if e not in set(own_edges)], per_process, extra=act_argv)
        argv = [scene, "--json", "--out", str(stack.work_dir / "out"), "--timeout", str(timeout),
                "--retry", str(retry), "--start-timeout", str(start_timeout)]
        for name, value in train.items():
            flag = f"--{name.replace('_', '-')}"
            argv += [flag] if value is True else ([] if value is False or value is None else [flag, str(value)])
        stack.start_supervisor(argv, stdout=subprocess.PIPE, extra=list(supervisor_extra))
        return BusRun(stack, scene, edges, own_edges, act_argv)

    try:
        yield make
    finally:
        for stack in stacks:
            stack.close()
