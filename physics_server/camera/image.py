"""Image files <-> H x W x 3 uint8 arrays. Pillow (the ``camera`` extra) is imported here only.

A file is refused from its header, before any pixel is decoded, when it holds more than
``MAX_PIXELS`` (Pillow's own decompression-bomb limit, about 89 megapixels: a 133-megapixel
JPEG would take about 1.9 GB decoded, where Pillow only warns).
"""
from __future__ import annotations

import io
import warnings
from pathlib import Path
from typing import Union

import numpy as np

from .errors import TrackingError

MAX_PIXELS = 89_478_485  # Pillow's Image.MAX_IMAGE_PIXELS default (it only warns above it)


def _pillow():
    try:
        from PIL import Image
    except ImportError as exc:  # the camera extra is not installed
        raise TrackingError("reading images needs Pillow: pip install 'clnet[camera]'") from exc
    return Image


def read_image(path: Union[str, Path]) -> np.ndarray:
    """An RGB uint8 array of the image file (PNG, JPEG, TIFF, ...)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError as exc:
        raise TrackingError(f"{path}: unreadable image: no such file") from exc
    except OSError as exc:
        raise TrackingError(f"{path}: unreadable image: {exc}") from exc
    return decode_image(data, str(path))


def decode_image(data: bytes, name: str) -> np.ndarray:
    """An RGB uint8 array of an image file's bytes; errors start with ``name``."""
    Image = _pillow()
    try:
        with warnings.catch_warnings():  # its bomb warning: _check_size refuses the frame instead
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data))
        with im:
            _check_size(name, im.size)
            return np.asarray(im.convert("RGB"))
    except TrackingError:
        raise
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as exc:
        raise TrackingError(f"{name}: unreadable image: {exc}") from exc


def _check_size(path, size: tuple[int, int]) -> None:
    """Refuse a frame too large to decode, from its header's width and height."""
    w, h = size
    if w * h > MAX_PIXELS:
        raise TrackingError(f"{path}: {w} x {h} pixels ({w * h / 1e6:.1f} megapixels) is more than the tracker "
                            f"reads ({MAX_PIXELS / 1e6:.1f} megapixels, Pillow's decompression-bomb limit); "
                            f"not decoded: take a smaller photo")


def write_image(path: Union[str, Path], frame: np.ndarray, **options) -> None:
    """Write an H x W x 3 uint8 frame (format from the file's suffix; ``options`` go to Pillow)."""
    _pillow().fromarray(np.asarray(frame, np.uint8)).save(path, **options)
