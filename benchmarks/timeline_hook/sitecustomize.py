"""A start-up timeline of every process of a bus run (benchmarks/bench_bus_startup.py --timeline).

Put on PYTHONPATH by the benchmark only; with ``CLNET_TIMELINE=<file>`` each Python process
appends JSON lines ``{"pid", "cmd", "event", "cpu", "gc", "t"}`` (gc: the collections of each generation so far) to that file (O_APPEND, one write a
line): when its interpreter reached this hook, each child it spawned, the first call of
each function named in ``MARKS`` (begin and end) and its exit. Without the variable it does
nothing. Wall clock (time.time), so the lines of all processes share one axis.
"""
from __future__ import annotations

import atexit
import functools
import gc
import importlib.abc
import json
import os
import resource
import sys
import time

PATH = os.environ.get("CLNET_TIMELINE")
# module -> attributes ("Class.method" allowed) whose first call is timed
MARKS = {
    "zenoh": ["open"],
    "physics_server.measure_late": ["measure"],
    "physics_server.server": ["main", "PhysicsServer.start", "PhysicsServer.serve"],
    "edge_agent.bus.node": ["serve"],
    "supervisor.runtime.bus": ["check_scene", "Presence.wait_roster", "RemotePhysics.setup", "publish_halt"],
    "supervisor.runtime.inproc": ["Trainer.configure", "Trainer._calibrate", "evaluate"],
    "supervisor.runtime.launcher": ["run_training", "Stack.start_agents", "Stack.start_router_on",
                                    "Stack.close"],
}


def _cmd() -> str:
    try:
        with open("/proc/self/cmdline", "rb") as fh:
            parts = fh.read().split(b"\0")
    except OSError:
        return "?"
    words = [p.decode(errors="replace") for p in parts[1:] if p]
    if words[:1] == ["-m"]:
        words = words[1:]
    name = os.path.basename(words[0]) if words else "python"
    if "--edge" in words:
        name += "-" + words[words.index("--edge") + 1]
    return name


def _cpu() -> float:
    """CPU seconds of this process so far (all its threads, the interpreter's start included)."""
    use = resource.getrusage(resource.RUSAGE_SELF)
    return use.ru_utime + use.ru_stime


def emit(event: str, when: float | None = None) -> None:
    line = json.dumps({"pid": os.getpid(), "cmd": CMD, "event": event, "cpu": _cpu(),
                       "gc": [g["collections"] for g in gc.get_stats()],
                       "t": time.time() if when is None else when}) + "\n"
    fd = os.open(PATH, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


def _timed_once(fn, label: str):
    seen = []

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        if seen:
            return fn(*args, **kwargs)
        seen.append(1)
        emit(f"{label} begin")
        try:
            return fn(*args, **kwargs)
        finally:
            emit(f"{label} end")
    return wrapper


def _patch(module) -> None:
    for dotted in MARKS.get(module.__name__, ()):
        owner, _, attr = dotted.rpartition(".")
        target = getattr(module, owner) if owner else module
        setattr(target, attr, _timed_once(getattr(target, attr), dotted))


class _Finder(importlib.abc.MetaPathFinder):
    """Wraps the loader of a module in MARKS so that its functions are patched once it ran."""

    def find_spec(self, name, path=None, target=None):
        if name not in MARKS:
            return None
        for finder in sys.meta_path:
            if finder is self:
                continue
            spec = finder.find_spec(name, path, target) if hasattr(finder, "find_spec") else None
            if spec is not None and spec.loader is not None:
                run = spec.loader.exec_module

                def exec_module(module, run=run):
                    run(module)
                    _patch(module)
                spec.loader.exec_module = exec_module
                return spec
        return None


def _audit(event: str, args) -> None:
    if event == "subprocess.Popen":
        argv = [str(a) for a in (args[1] or [])]
        words = argv[2:] if argv[1:2] == ["-m"] else argv[1:]
        name = os.path.basename(words[0]) if words else argv[0]
        if "--edge" in words:
            name += "-" + words[words.index("--edge") + 1]
        emit(f"spawn {name}")


def _exec_time() -> float:
    """When the kernel started this process (10 ms ticks): /proc/self/stat's starttime."""
    with open("/proc/self/stat") as fh:
        ticks = int(fh.read().rsplit(")", 1)[1].split()[19])
    with open("/proc/uptime") as fh:
        up = float(fh.read().split()[0])
    return time.time() - up + ticks / os.sysconf("SC_CLK_TCK")


if PATH:
    CMD = _cmd()
    emit("exec", _exec_time())
    emit("interpreter up")
    sys.meta_path.insert(0, _Finder())
    sys.addaudithook(_audit)
    atexit.register(lambda: emit("exit" + (" (scipy was imported)" if "scipy" in sys.modules else "")))
