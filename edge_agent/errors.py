"""The error tree of the edge agent and the wire protocol: one base, a child per kind of failure."""
from __future__ import annotations


class EdgeAgentError(Exception):
    """Base of every error raised by edge_agent."""


class ProtocolError(EdgeAgentError, ValueError):
    """Bytes or a message that break the wire protocol; the message names the problem."""


class Oversized(ProtocolError):
    """A payload larger than the receiver's size limit (refused before it is unpacked)."""


class MalformedMessage(ProtocolError):
    """Not msgpack, truncated, not a map, a missing/unknown/wrongly typed field, a non-finite float."""


class UnknownKind(MalformedMessage):
    """A well-formed map whose ``kind`` this schema version does not define."""


class WrongVersion(ProtocolError):
    """The payload's schema version ``v`` is not ours."""


class WrongRun(ProtocolError):
    """The payload belongs to another run than the receiver's."""


class MisaddressedMessage(ProtocolError):
    """A message on a key that is not its own: another kind's channel or another edge's key."""


class InvalidId(ProtocolError):
    """A run, edge or group id that cannot be a Zenoh key chunk (empty, ``/``, ``*``, ...)."""


class RefusedError(EdgeAgentError):
    """An agent refused a message; raised by :meth:`Refused.raise_error` for in-process callers.

    ``reason`` is one of the codes in :class:`edge_agent.protocol.Reason`.
    """

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(f"{reason}: {text}")
        self.reason = reason
        self.text = text


class ActuatorError(EdgeAgentError, ValueError):
    """An actuator was built or driven with a bad value (non-finite, outside its range, ...)."""


class AgentStateError(EdgeAgentError, ValueError):
    """A snapshot (state file) that cannot be restored: wrong format, or an actuator elsewhere."""


class StoppingError(AgentStateError):
    """A request reached an agent whose state file is closed (its process is stopping): it
    is dropped without a reply, so the sender re-sends it to the agent that comes next."""
