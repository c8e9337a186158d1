"""Agent hosting modes: every edge of the run in one process (--all-of-run, roster from the
physics server), and replicas that each take a free edge (--any-free-edge, compose's
scalable service). Truth: the in-process L."""
from __future__ import annotations

import json
import subprocess
import threading

import numpy as np
import zenoh

from edge_agent import protocol as p
from edge_agent.bus.zenoh_config import zenoh_config
from supervisor.runtime.launcher import Stack
from supervisor.pytest_plugin import inproc_summary


def train(stack: Stack, seed: int, steps: int) -> dict:
    sup = stack.start_supervisor(["symmetry-sim", "--seed", str(seed), "--steps", str(steps), "--json"],
                                 stdout=subprocess.PIPE)
    out, _ = sup.communicate(timeout=120)
    assert sup.returncode == 0, stack.log("supervisor")
    return json.loads(out.decode().strip().splitlines()[-1])


def test_all_of_run_hosts_every_edge_in_one_process(clnet_router, tmp_path):
    with Stack("all-of-run", tmp_path) as stack:
        stack.endpoint = clnet_router
        stack.start_physics("symmetry-sim", seed=8)
        stack.start_agent_mode("--all-of-run")
        summary = train(stack, 8, 4)
    np.testing.assert_allclose(summary["L_final"], inproc_summary("symmetry-sim", seed=8, steps=4)["L_final"],
                               rtol=0, atol=1e-12)


def test_any_free_edge_replicas_cover_the_roster(clnet_router, tmp_path):
    with Stack("any-free", tmp_path) as stack, zenoh.open(zenoh_config(connect=[clnet_router])) as session:
        stack.endpoint = clnet_router
        stack.start_physics("symmetry-sim", seed=9)
        count, cond = [0], threading.Condition()

        def on_token(sample):
            with cond:
                count[0] += 1 if sample.kind == zenoh.SampleKind.PUT else -1
                cond.notify_all()
        session.liveliness().declare_subscriber(p.agents_pattern(stack.run), on_token)
        for k in range(5):  # one replica at a time, each after the previous one holds its edge
            stack.start_agent_mode("--any-free-edge", name=f"replica-{k}")
            with cond:
                assert cond.wait_for(lambda: count[0] == k + 1, timeout=60), stack.log(f"replica-{k}")
        summary = train(stack, 9, 3)
    np.testing.assert_allclose(summary["L_final"], inproc_summary("symmetry-sim", seed=9, steps=3)["L_final"],
                               rtol=0, atol=1e-12)


def test_replicas_started_all_at_once_get_distinct_edges_and_train(clnet_router, tmp_path):
    """docker-compose's start: the physics server and five --any-free-edge replicas at the
    same instant (they used to grab the same edge 2 times in 2); the claims make it race-free."""
    with Stack("at-once", tmp_path) as stack:
        stack.endpoint = clnet_router
        stack.start_physics("symmetry-sim", seed=9)
        for k in range(5):
            stack.start_agent_mode("--any-free-edge", name=f"replica-{k}")
        summary = train(stack, 9, 3)  # the full roster of five came up: five distinct edges
        logs = [stack.log(f"replica-{k}") for k in range(5)]
    assert not any("already held" in log or "Error" in log for log in logs), logs
    np.testing.assert_allclose(summary["L_final"], inproc_summary("symmetry-sim", seed=9, steps=3)["L_final"],
                               rtol=0, atol=1e-12)

