"""The error tree of the physics side: one base, a child per kind of failure."""
from __future__ import annotations


class PhysicsError(Exception):
    """Base of every error raised by physics_server."""


class SceneError(PhysicsError, ValueError):
    """A scene description is malformed; the message names the bad field."""


class NetworkError(PhysicsError, ValueError):
    """Network arrays are inconsistent, non-finite or out of range."""


class SolverError(PhysicsError):
    """A solver was asked for something it cannot do (e.g. linear solve of a nonlinear scene)."""
