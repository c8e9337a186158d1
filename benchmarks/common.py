"""Shared bits of the benchmark scripts: timing proxies for the trainer's two ports, fits."""
from __future__ import annotations

import time
from collections import defaultdict
from typing import Sequence

import numpy as np


class Timed:
    """Wraps an object; calls of the named methods add their wall time to ``seconds[name]``."""

    def __init__(self, inner, names: Sequence[str]):
        self._inner = inner
        self._names = set(names)
        self.seconds: dict[str, float] = defaultdict(float)

    def __getattr__(self, name):
        value = getattr(self._inner, name)
        if name not in self._names or not callable(value):
            return value

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                out = value(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - t0
            certify_s = getattr(getattr(out, "result", None), "certify_s", 0.0)
            if certify_s:   # a relaxed State: its minimum check, part of this call's time
                self.seconds["certify"] += certify_s
                self.seconds[name] -= certify_s
            return out
        return timed


def power_fit(sizes: Sequence[float], times: Sequence[float]) -> tuple[float, float]:
    """Least-squares fit t = a E^b on log-log axes; returns (b, a)."""
    x, y = np.log(np.asarray(sizes, float)), np.log(np.asarray(times, float))
    b, log_a = np.polyfit(x, y, 1)
    return float(b), float(np.exp(log_a))


# The paper's first author's code on this machine (shared/MEASURED.md, 2026-12-14):
# a learning step at 500 and 5,000 edges (the latter with FIRE unconverged at its cap).
REFERENCE_STEP = ((500, 5000), (1.2, 25.0))


def conditions() -> str:
    """One line for beside a run's figures: the machine's load average (1, 5, 15 min) and
    the factorisation backend Newton uses (qdldl, or PARDISO where MKL loads)."""
    import os
    from physics_server.solvers.factor import BACKEND, resolve_backend
    load = ", ".join(f"{v:.2f}" for v in os.getloadavg())
    return f"load average {load}; factorisation: {resolve_backend()} (CLNET_FACTOR={BACKEND}); {os.cpu_count()} cores"
