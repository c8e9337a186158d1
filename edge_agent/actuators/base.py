"""The actuator interface: what turns an edge's turnbuckle. The agent talks to it through
``Actuator`` only; which actuator an agent uses is a plug-in (``edge_agent.actuators.plugins``,
docs/ACTUATORS.md)."""
from __future__ import annotations

from typing import Callable, Protocol, runtime_checkable


@runtime_checkable
class Actuator(Protocol):
    """A length actuator with a range; it reports where it actually went."""

    @property
    def position(self) -> float:
        """Current length L."""

    @property
    def range(self) -> tuple[float, float]:
        """(L_min, L_max): it never goes outside."""

    @property
    def quantum(self) -> float:
        """The length of one step (0: continuous)."""

    def move_to(self, target: float) -> float:
        """Move as close to ``target`` as the hardware allows; return the L reached. On a
        fault raise ``ActuatorError``; ``position`` (or ``read_position()``, where the
        actuator has it) must then say where it really is (docs/ACTUATORS.md)."""

    def snapshot(self) -> dict:
        """Primitive-valued dict from which the actuator can be restored (state file)."""


# Optional members, not in the Protocol (an isinstance check would demand them):
#   stop() -> None   emergency stop: halt the motor at once, from any thread, even while a
#                    move_to is waiting on the device; that move then raises (abandoned).
#   home() -> None   find the device's reference (a limit switch); called once when the agent
#                    builds its actuator at Configure, before it moves to the configured L.
def stop_actuator(actuator: object) -> bool:
    """Call the actuator's optional ``stop()``; False when it has none (nothing to stop)."""
    stop = getattr(actuator, "stop", None)
    if not callable(stop):
        return False
    stop()
    return True


class DeviceBase:
    """The read-only part of the Actuator interface for a device that keeps ``_position``
    (where it last was), ``_min``/``_max`` (its range) and ``_quantum`` (one step)."""

    _position: float
    _min: float
    _max: float
    _quantum: float

    @property
    def position(self) -> float:
        return self._position

    @property
    def range(self) -> tuple[float, float]:
        return (self._min, self._max)

    @property
    def quantum(self) -> float:
        return self._quantum


# (L, L_min, L_max, quantum) -> actuator placed at (or as near as it can to) L
ActuatorFactory = Callable[[float, float, float, float], Actuator]
