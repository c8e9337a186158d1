"""Camera marker tracking (paper Sec. IV A): where the network's pink markers are in a photo.

numpy and scipy only; Pillow (the ``camera`` extra) is imported lazily, by image.py alone.
``render.py`` makes synthetic frames with known truth; ``track.py`` finds the markers
(``blobs.py``), the camera's calibration (``constellation.py``, ``calibration.py``) and
each marker's identity, and returns scene positions. ``lens.py`` models lens distortion
(numpy); ``checkerboard.py`` fits it from checkerboard photos (OpenCV, imported lazily).
"""
from __future__ import annotations

from .calibration import Calibration, fit_calibration, read_calibration, write_calibration
from .errors import TrackingError
from .lens import Lens
from .markers import joint_positions, marker_positions, turnbuckle_lengths
from .render import Nuisance, Rendered, fit_camera, render_frame
from .track import TrackResult, track, track_scene

__all__ = ["Lens", "Calibration", "fit_calibration", "read_calibration", "write_calibration", "TrackingError",
           "joint_positions", "marker_positions", "turnbuckle_lengths", "Nuisance", "Rendered",
           "fit_camera", "render_frame", "TrackResult", "track", "track_scene"]
