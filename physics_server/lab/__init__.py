"""The lab: a real (or rehearsed) network measured at the bench instead of simulated.

``MeasuredService`` (service.py) is the physics service of PROTOCOL.md answered from
measurements; a ``Bench`` (bench.py) says what to set and measures node positions
(``CameraBench``: a photo tracked by physics_server.camera; ``TypedBench``: typed in);
``RehearsalBench`` (rehearsal.py) is a simulated bench; ``LabRecord`` (record.py) keeps
every measurement's frame and fitted markers. A camera bench takes a photo only if it is
new and complete (photos.py) and shows the held nodes and turnbuckles where they should be
(trust.py); its photos come from a camera plug-in (cameras/: ``folder``, ``opencv``). No
zenoh here.
"""
from __future__ import annotations

from .bench import Bench, CameraBench, Held, Measurement, Setting, TypedBench, make_setting, track_setting
from .record import LabRecord
from .rehearsal import RehearsalBench
from .service import MeasuredService

__all__ = ["Bench", "CameraBench", "Held", "Measurement", "Setting", "TypedBench", "make_setting",
           "track_setting", "LabRecord", "RehearsalBench", "MeasuredService"]
