"""ASE's FIRE on a clnet network, for comparison (ase is a benchmark-only dependency).

The adapter itself is supervisor.studies.bench.ase_fire (per-DOF holds, one FixCartesian per mask
pattern); this wrapper relaxes a network with only its frame held, from its positions.
"""
from __future__ import annotations

from physics_server.network import Hold, Network
from supervisor.studies.bench import Case, ase_fire as _ase_fire


def ase_fire(net: Network, fmax: float, steps: int = 1_000_000) -> dict:
    """Relax ``net`` (frame held) with ase.optimize.FIRE's defaults: steps, wall_s,
    converged, fmax, energy, x. Raises ImportError without ase."""
    case = Case(scene="network", network=net, hold=Hold.frame(net), x0=net.positions, scale=1.0, task="")
    result = _ase_fire(case, fmax, steps)
    if result is None:
        raise ImportError("ase is not installed (pip install ase)")
    return result
