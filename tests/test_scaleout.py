"""The scale-out rehearsal (benchmarks/bench_scaleout.py) in small: two network namespaces
as hosts, a router on each, meshed; the learned L equals the in-process run's to the bit.
Also the launcher's command prefix (``wrapper``) for every component, which the rehearsal
uses to place routers, the physics server and the supervisor in namespaces."""
from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from supervisor.runtime.launcher import Stack

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_scaleout.py"
needs_netns = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                 reason="needs root and ip netns")


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_scaleout", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, module)  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def environ_of(pid: int) -> list[bytes]:
    return Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")


def wait_for_python(pid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if Path(f"/proc/{pid}/exe").resolve().name.startswith("python"):
            return True
        time.sleep(0.01)
    return False


def test_router_physics_and_supervisor_start_through_a_wrapper_that_keeps_the_pid(tmp_path):
    wrapper = ["env", "CLNET_WRAPPED=1"]  # execs the command, as `ip netns exec NS` does
    with Stack("wrapped", tmp_path) as stack:
        stack.start_router(wrapper=wrapper)
        physics = stack.start_physics("symmetry-sim", seed=1, wrapper=wrapper)
        sup = stack.start_supervisor(["symmetry-sim", "--seed", "1", "--steps", "1", "--start-timeout", "60"],
                                     wrapper=wrapper)
        for proc in (stack.procs["router"], physics, sup):
            assert wait_for_python(proc.pid)  # `env` execed python in the same process
            assert b"CLNET_WRAPPED=1" in environ_of(proc.pid)
    assert all(proc.poll() is not None for proc in stack.procs.values())


def test_split_keeps_order_and_sizes():
    bench = load_bench()
    parts = bench.split([str(k) for k in range(10)], 3)
    assert [len(p) for p in parts] == [3, 4, 3]
    assert sum(parts, []) == [str(k) for k in range(10)]


BURN = """
import sys, time
while time.process_time() < 0.4:   # user CPU, as /proc/<pid>/stat counts it
    pass
print(time.process_time(), flush=True)
sys.stdin.readline()
"""


def test_cpu_seconds_reads_what_a_process_itself_counts_and_a_dead_one_as_zero():
    bench = load_bench()
    proc = subprocess.Popen([sys.executable, "-c", BURN], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        own = float(proc.stdout.readline())
        seen = bench.cpu_seconds([proc.pid])
        assert abs(seen - own) < 0.05   # clock ticks of 10 ms, and start-up before the loop
        assert bench.cpu_seconds([proc.pid, proc.pid]) == pytest.approx(2 * seen, abs=0.02)
    finally:
        proc.kill()
        proc.wait()
    assert bench.cpu_seconds([proc.pid]) == 0.0


def test_cpu_per_step_is_the_difference_from_the_second_row_over_the_rows_between():
    bench = load_bench()
    marks = [(1, {"a": 5.0}), (2, {"a": 6.0}), (3, {"a": 6.5}), (6, {"a": 8.0})]
    assert bench._cpu_per_step(marks) == {"a": pytest.approx(0.5)}   # (8 - 6) / (6 - 2)
    assert bench._cpu_per_step(marks[:2]) == {}


def test_a_listener_of_many_edges_subscribes_to_one_wildcard():
    from edge_agent import protocol as p
    few = [str(k) for k in range(p.EXACT_KEYS_UP_TO)]
    assert p.reply_patterns("r", few) == [p.reply_key("r", e) for e in few] + [p.group_reply_pattern("r")]
    assert p.reply_patterns("r", few + ["x"]) == [p.edge_pattern("r", "reply"), p.group_reply_pattern("r")]


def test_mesh_and_star_router_configs():
    bench = load_bench()
    assert bench.router_config(0, 3, "mesh")["connect"]["endpoints"] == []
    assert len(bench.router_config(2, 3, "mesh")["connect"]["endpoints"]) == 2
    assert bench.router_config(2, 3, "star")["connect"]["endpoints"] == [f"tcp/{bench.Lan.addr(0)}:{bench.PORT}"]
    assert bench.router_config(1, 3, "mesh")["transport"]["shared_memory"]["enabled"] is False


@pytest.mark.netns
@needs_netns
@pytest.mark.parametrize("size", [300, 600], ids=["by-edge", "by-group"])  # 2 processes of ~157 / ~315 edges
def test_two_namespaces_learn_the_in_process_L_and_leave_nothing_behind(tmp_path, size):
    """Processes of more than 256 edges declare by group (PROTOCOL.md 17): across two routers too."""
    bench = load_bench()
    figures = bench.rehearse(hosts=2, size=size, steps=3, work=tmp_path, deadline_s=60)
    assert figures["L_equal"] and figures["max_abs_L_diff"] == 0.0
    assert figures["links"] == 1 and figures["agent_processes"] == 2
    assert figures["observed"]["by_channel"]["group/batch"][0] == 4  # 2 groups x 2 phases a step
    assert figures["wire_per_step"]["bytes"] > 10_000  # host 1's batches crossed the LAN, not shared memory
    assert set(figures["cpu_per_step_s"]) == {"physics server", "supervisor", "agents", "routers"}
    tag = f"clso{os.getpid()}"
    assert tag not in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout


@pytest.mark.netns
@needs_netns
def test_access_control_on_every_router_of_the_mesh_stops_a_forged_halt_at_its_source(tmp_path):
    """Each router checks its own components (the run's policy), the routers know each other
    by certificate (mutual TLS): the run learns the in-process L while a process on host 1
    with its agents' credentials puts halts; host 0 sees only the supervisor's own halt."""
    bench = load_bench()
    figures = bench.rehearse(hosts=2, size=300, steps=4, work=tmp_path / "agent", deadline_s=60,
                             secure=True, forge_halts=True)
    assert figures["L_equal"] and figures["steps"] == 4
    assert figures["halts_observed"] == 1  # the supervisor's, at the end
    assert figures["wire_per_step"]["bytes"] > 5_000  # the batches crossed the LAN (over TLS)


@pytest.mark.netns
@needs_netns
def test_the_same_forger_with_the_supervisors_credentials_ends_the_run(tmp_path):
    """The control for the test above: its forger's halts do end a run when their sender may halt:
    while the supervisor drives it, or before (a halt is latched: the supervisor asks at start,
    is told by a component that holds it, and refuses, exit 4)."""
    bench = load_bench()
    with pytest.raises(RuntimeError, match="this supervisor did not send|exit 4: supervisor: halted: forged"):
        bench.rehearse(hosts=2, size=300, steps=40, work=tmp_path / "sup", deadline_s=60,
                       secure=True, forge_halts=True, forge_as="supervisor")
