"""The one error of the camera tracker."""
from __future__ import annotations

from ..errors import PhysicsError


class TrackingError(PhysicsError, ValueError):
    """A frame cannot be tracked; the message names the frame and what is wrong with it."""
