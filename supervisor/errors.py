"""The supervisor's error tree: one base, a child per kind of failure (no I/O, no imports
beyond the physics base error, so the phase machine and the CLI can both use it)."""
from __future__ import annotations

from physics_server.errors import PhysicsError


class SupervisorError(Exception):
    """Base of every error raised by the supervisor."""


class PhaseError(SupervisorError, RuntimeError):
    """An event arrived that the current phase does not allow (stale, early, unknown edge)."""


class TrainingError(SupervisorError, RuntimeError):
    """A step could not be completed (a refused message, a wrong reply); names the edge."""


class RemotePhysicsError(SupervisorError, PhysicsError):
    """The physics server failed a request or did not answer in time (the message says which).

    Also a PhysicsError: the Trainer ends a run on a physics failure the same way in
    process and over the bus. ``code`` is the server's typed error code (PROTOCOL.md)."""

    def __init__(self, message: str, code: str = "") -> None:
        super().__init__(message)
        self.code = code


class LaunchError(SupervisorError, RuntimeError):
    """A component could not be started (the message names it and where its log is)."""


class BenchError(SupervisorError, ValueError):
    """A benchmark was asked for something that makes no sense (names the argument)."""
