"""Stiffness as a learning degree of freedom: the local rule and a simulated tunable spring.

The rule (docs/BEYOND.md derives it): an edge of stiffness k, natural length l and
turnbuckle L stores u = k/2 delta^2 (delta = s - l - L; a tension-only spring uses
max(delta, 0)). The coupled-learning contrast C = U_C - U_F has, at the two relaxed states,
dC/dk = 1/2 (delta_C^2 - delta_F^2) (the states' own change does not enter: both are
equilibria of their holds), so gradient descent on C is

    dk = -(alpha_k / 2) (delta_C^2 - delta_F^2)

from the edge's own free and clamped lengths and its own rest length: local, like
dL = alpha (s_C - s_F). The stiffness actuator has the turnbuckle's interface
(``edge_agent.actuators.simulation.Actuator``) with k in place of L: a plug-in of the same entry-point
group, called with ``L=k, L_min=k_min, L_max=k_max, quantum=k_quantum``.

Standard library only: this runs on the agent's board.
"""
from __future__ import annotations

from typing import Any, Mapping

from edge_agent.actuators.simulation import SimulatedDevice, SimulatedTurnbuckle, _simulated_options
from edge_agent.errors import ActuatorError

SNAPSHOT_KIND = "simulated_stiffness"
PLUGIN_NAME = "simulated-stiffness"


def extension(s: float, rest: float, slack: bool) -> float:
    """delta = s - rest, or max(delta, 0) for a tension-only spring (it stores nothing slack)."""
    delta = s - rest
    return delta if not slack or delta > 0.0 else 0.0


def stiffness_update(alpha_k: float, s_free: float, s_clamped: float, rest: float, slack: bool) -> float:
    """dk = -(alpha_k / 2) (delta_C^2 - delta_F^2), the contrast's gradient step in k.

    The float operations are spelled out in this order because the agent bank repeats them
    in numpy: the same operations in the same order give the same bits."""
    free = extension(s_free, rest, slack)
    clamped = extension(s_clamped, rest, slack)
    return -(alpha_k / 2.0) * (clamped * clamped - free * free)


class SimulatedStiffness(SimulatedTurnbuckle):
    """A tunable-stiffness spring set in whole steps of ``quantum`` (0: continuous) within
    [k_min, k_max], k_min > 0 (a spring of no stiffness holds nothing: the network would go
    floppy). The grid and range ends are the turnbuckle's (``SimulatedTurnbuckle``)."""

    def __init__(self, k: float, k_min: float, k_max: float, quantum: float = 0.0) -> None:
        if not (isinstance(k_min, (int, float)) and k_min > 0):
            raise ActuatorError(f"k_min must be > 0 (a spring with no stiffness holds nothing), got {k_min!r}")
        super().__init__(k, k_min, k_max, quantum)

    def snapshot(self) -> dict:
        return {**super().snapshot(), "kind": SNAPSHOT_KIND}

    @classmethod
    def from_snapshot(cls, snap: dict) -> "SimulatedStiffness":
        if not isinstance(snap, Mapping) or snap.get("kind") != SNAPSHOT_KIND:
            kind = snap.get("kind") if isinstance(snap, Mapping) else type(snap).__name__
            raise ActuatorError(f"snapshot is of a {kind!r}, not a {SNAPSHOT_KIND}")
        turnbuckle = SimulatedTurnbuckle.from_snapshot({**snap, "kind": "simulated_turnbuckle"})
        out = cls(snap["reference"], snap["L_min"], snap["L_max"], snap["quantum"])
        out._n, out._continuous = turnbuckle._n, turnbuckle._continuous
        return out

    def __repr__(self) -> str:
        return (f"SimulatedStiffness(k={self.position!r}, k_min={self._min!r}, k_max={self._max!r}, "
                f"quantum={self._quantum!r})")


def simulated_stiffness(*, edge: str, L: float, L_min: float, L_max: float, quantum: float = 0.0,
                        **options: str) -> Any:
    """The ``simulated-stiffness`` plug-in (``L`` is k here): the exact ``SimulatedStiffness``
    with no option; with the ``simulated`` plug-in's options (noise, backlash, seed,
    stall_after, stall_at) a ``SimulatedDevice`` moving k, seeded per edge."""
    opts = _simulated_options(options)
    if not (L_min > 0):
        raise ActuatorError(f"k_min must be > 0 (a spring with no stiffness holds nothing), got {L_min!r}")
    if not options:
        return SimulatedStiffness(L, L_min, L_max, quantum)
    return SimulatedDevice(edge, L, L_min, L_max, quantum, **opts)


def _restore(snapshot: Mapping[str, Any], *, edge: str, L: float, L_min: float, L_max: float,
             quantum: float = 0.0, **options: str) -> Any:
    if not options:
        return SimulatedStiffness.from_snapshot(dict(snapshot))
    device = simulated_stiffness(edge=edge, L=L, L_min=L_min, L_max=L_max, quantum=quantum, **options)
    assert isinstance(device, SimulatedDevice)
    return device._restore_state(snapshot)


simulated_stiffness.check_options = _simulated_options  # type: ignore[attr-defined]
simulated_stiffness.restore = _restore  # type: ignore[attr-defined]
