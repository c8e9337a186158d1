"""An agent in its own network namespace (root, `ip netns`), cut off mid-run: the
supervisor's barrier times out naming that edge, saves the run and exits non-zero, while
the agents on loopback carried on until then. Traffic stays inside a veth pair the test
creates and removes."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading

import pytest
import zenoh

from edge_agent import protocol as p
from edge_agent.bus.zenoh_config import zenoh_config
from supervisor.runtime.launcher import Stack, free_port

pytestmark = [pytest.mark.netns, pytest.mark.slow,
              pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="needs root and ip netns")]


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def namespace():
    tag = os.getpid() % 10000
    ns, host_if, ns_if = f"clnet{tag}", f"clh{tag}", f"cln{tag}"
    host, guest = f"10.201.{tag % 250}.1", f"10.201.{tag % 250}.2"
    ip("netns", "add", ns)
    try:
        ip("link", "add", host_if, "type", "veth", "peer", "name", ns_if)
        ip("link", "set", ns_if, "netns", ns)
        ip("addr", "add", f"{host}/30", "dev", host_if)
        ip("link", "set", host_if, "up")
        ip("netns", "exec", ns, "ip", "addr", "add", f"{guest}/30", "dev", ns_if)
        ip("netns", "exec", ns, "ip", "link", "set", ns_if, "up")
        ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield ns, host_if, host
    finally:
        subprocess.run(["ip", "link", "del", host_if], capture_output=True)
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def test_agent_in_a_namespace_cut_off_mid_run_is_named_by_the_timeout(namespace, tmp_path):
    ns, host_if, host = namespace
    port = free_port()
    router_conf = tmp_path / "router.json5"
    router_conf.write_text(json.dumps({"mode": "router", "scouting": {"multicast": {"enabled": False}},
                                       "listen": {"endpoints": [f"tcp/127.0.0.1:{port}", f"tcp/{host}:{port}"]}}))
    with Stack("netns", tmp_path / "stack") as stack:
        stack.start_router(config=str(router_conf))
        stack.start_physics("symmetry-sim", seed=1)
        stack.start_agents(["0", "1", "2", "3"])
        guest_conf = tmp_path / "agent-4.json5"
        guest_conf.write_text(json.dumps({"mode": "client", "scouting": {"multicast": {"enabled": False}},
                                          "connect": {"endpoints": [f"tcp/{host}:{port}"]}}))
        stack.start_agent(["4"], config=str(guest_conf), wrapper=["ip", "netns", "exec", ns])
        with zenoh.open(zenoh_config(connect=[stack.endpoint])) as session:
            reached = threading.Event()
            session.declare_subscriber(p.state_key(stack.run, "4"),
                                       lambda s: reached.set() if p.decode(s.payload.to_bytes()).step >= 2 else None)
            sup = stack.start_supervisor(["symmetry-sim", "--seed", "1", "--steps", "50", "--json",
                                          "--timeout", "3", "--retry", "0.5", "--out", str(tmp_path / "out")],
                                         stdout=subprocess.PIPE)
            assert reached.wait(60), stack.log("supervisor")
            ip("link", "set", host_if, "down")  # the agent of edge 4 is cut off
            out, _ = sup.communicate(timeout=120)
        stack.kill("agent-4")  # cut off: it cannot hear the Halt, and a clean close would wait for the link
    summary = json.loads(out.decode().strip().splitlines()[-1])
    assert sup.returncode == 1
    assert "edge(s) 4" in summary["halt_message"] and "timed out" in summary["halt_message"]
    assert 2 <= summary["steps"] < 50
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["halted"] == "failed"
