"""The pytest plugin's fixture, used as a user would: their own agent for one edge (here an
``AgentNode`` in the test process) trains against the physics server and supervisor the
fixture started, and the run learns what the in-process reference learns."""
from __future__ import annotations

import threading

import numpy as np
import zenoh

from edge_agent.bus.node import AgentNode
from supervisor.pytest_plugin import inproc_summary


def test_users_own_agent_trains_against_the_fixture_stack(clnet_run, tmp_path):
    run = clnet_run("symmetry-sim", own_edges=["3"], seed=6, steps=4)
    with zenoh.open(run.zenoh_config()) as session:
        node = AgentNode(session, run.run, ["3"], tmp_path / "my-agent", halted=threading.Event())
        node.start()
        result = run.wait()
        assert node.halted.wait(10)  # the supervisor's Halt reached the user's agent too
        assert node.agent("3").completed_step == 4
        node.close()
    assert result.returncode == 0
    np.testing.assert_allclose(result.summary["L_final"], inproc_summary("symmetry-sim", seed=6, steps=4)["L_final"],
                               rtol=0, atol=1e-12)
