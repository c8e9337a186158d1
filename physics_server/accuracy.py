"""What a calibration found (``Physics.calibrate``): light, so a bus supervisor reads it without scipy."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass(frozen=True)
class SignalAccuracy:
    """Outcome of ``calibrate``: the ftol chosen and the signal's estimated error there."""

    ftol: float
    tight_ftol: float
    abs_error: float
    rel_error: float
    signal_scale: float
    target_rel: float
    met: bool
    free_is_minimum: Optional[bool] = None  # the certified reference free state

    def as_dict(self) -> dict:
        return {k: (v if v is None else bool(v) if isinstance(v, (bool, np.bool_)) else float(v))
                for k, v in self.__dict__.items()}
