"""Over the bus (separate processes, one router) the learned L equals the in-process L.

The second method is the in-process reference loop (``supervisor.runtime.inproc``); the bus runs
the same agent and phase-machine code behind Zenoh adapters, so L must agree to 1e-12.
Both runs share one router at the same time, in different namespaces, so this also shows
that two runs on one router do not interfere.
"""
from __future__ import annotations

import numpy as np

from supervisor.pytest_plugin import inproc_summary


# (scene, options, agents per process): 1 = per-edge messages; more = batches per process. With
# sensor noise each measurement draws from the run's generator: relaxing the clamped state
# ahead of the free barrier (PROTOCOL.md section 5) must draw as the in-process order does.
CASES = [("symmetry-sim", dict(seed=1, steps=10), 1), ("symmetry-sim", dict(seed=7, steps=6), 5),
         ("nonlinear-39", dict(seed=3, steps=6), 4), ("symmetry-sim", dict(seed=2, steps=8, noise=0.001), 5)]


def test_bus_runs_learn_the_same_L_as_in_process(clnet_run):
    runs = [(scene, opts, clnet_run(scene, per_process=per, **opts)) for scene, opts, per in CASES]
    for scene, opts, run in runs:
        result = run.wait()
        ref = inproc_summary(scene, **opts)
        assert ref["steps"] > 0, ref["halt_message"]  # a reference that trained, or the test proves nothing
        assert result.summary is not None, result.stdout
        assert result.summary["halted"] == ref["halted"], result.summary["halt_message"]
        assert result.summary["steps"] == ref["steps"]
        assert result.returncode == (1 if ref["halted"] == "failed" else 0)
        np.testing.assert_allclose(result.summary["L_final"], ref["L_final"], rtol=0, atol=1e-12)
        assert result.summary["run"] == run.run


def test_peer_mode_without_a_router_learns_the_same_L(tmp_path):
    """Zenoh peer mode: the physics server listens, every other component connects to it."""
    import json
    import socket
    import subprocess

    from supervisor.runtime.launcher import Stack
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    listen = tmp_path / "physics-peer.json5"
    listen.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                  "scouting": {"multicast": {"enabled": False}}}))
    peer = ["--mode", "peer", "--listen", "tcp/127.0.0.1:0"]
    with Stack("peer-run", tmp_path / "stack") as stack:
        stack.endpoint = f"tcp/127.0.0.1:{port}"
        stack.start_physics("symmetry-sim", seed=1, config=str(listen))
        stack.start_agents(["0", "1", "2", "3", "4"], extra=peer)
        sup = stack.start_supervisor(["symmetry-sim", "--seed", "1", "--steps", "5", "--json"], extra=peer,
                                     stdout=subprocess.PIPE)
        out, _ = sup.communicate(timeout=120)
        assert sup.returncode == 0, stack.log("supervisor")
    summary = json.loads(out.decode().strip().splitlines()[-1])
    np.testing.assert_allclose(summary["L_final"], inproc_summary("symmetry-sim", seed=1, steps=5)["L_final"],
                               rtol=0, atol=1e-12)
