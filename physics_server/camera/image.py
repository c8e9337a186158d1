"""Image files <-> H x W x 3 uint8 arrays. Pillow (the ``camera`` extra) is imported here only."""
from __future__ import annotations

from pathlib import Path
from typing import Union

import numpy as np

from .errors import TrackingError


def _pillow():
    try:
        from PIL import Image
    except ImportError as exc:  # the camera extra is not installed
        raise TrackingError("reading images needs Pillow: pip install 'clnet[camera]'") from exc
    return Image


def read_image(path: Union[str, Path]) -> np.ndarray:
    """An RGB uint8 array of the image file (PNG, JPEG, TIFF, ...)."""
    Image = _pillow()
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except FileNotFoundError as exc:
        raise TrackingError(f"{path}: unreadable image: no such file") from exc
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        raise TrackingError(f"{path}: unreadable image: {exc}") from exc


def write_image(path: Union[str, Path], frame: np.ndarray, **options) -> None:
    """Write an H x W x 3 uint8 frame (format from the file's suffix; ``options`` go to Pillow)."""
    _pillow().fromarray(np.asarray(frame, np.uint8)).save(path, **options)
