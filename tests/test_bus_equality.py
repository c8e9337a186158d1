"""Over the bus (separate processes, one router) the learned L equals the in-process L.

The second method is the in-process reference loop (``supervisor.inproc``); the bus runs
the same agent and phase-machine code behind Zenoh adapters, so L must agree to 1e-12.
Both runs share one router at the same time, in different namespaces, so this also shows
that two runs on one router do not interfere.
"""
from __future__ import annotations

import numpy as np

from supervisor.pytest_plugin import inproc_summary


CASES = [("symmetry-sim", dict(seed=1, steps=10), 1), ("nonlinear-39", dict(seed=3, steps=6), 4)]


def test_bus_runs_learn_the_same_L_as_in_process(clnet_run):
    runs = [(scene, opts, clnet_run(scene, per_process=per, **opts)) for scene, opts, per in CASES]
    for scene, opts, run in runs:
        result = run.wait()
        ref = inproc_summary(scene, **opts)
        assert result.summary is not None, result.stdout
        assert result.summary["halted"] == ref["halted"], result.summary["halt_message"]
        assert result.summary["steps"] == ref["steps"]
        assert result.returncode == (1 if ref["halted"] == "failed" else 0)
        np.testing.assert_allclose(result.summary["L_final"], ref["L_final"], rtol=0, atol=1e-12)
        assert result.summary["run"] == run.run
