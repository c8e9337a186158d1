"""The ``opencv`` camera: each phase's photo grabbed from a device (or a video file or
stream) through OpenCV (``opencv-python-headless``, the ``camera`` extra; imported only
when this camera is opened).

Options: ``device`` (a device index such as ``0``, the default, or a file or stream URL),
``flush`` (frames read and dropped before the photo, so that a device's buffer does not give
a frame from before the bench was set; default 4 for a device index, 0 for a file, whose
frames are the photos in order). Each phase asks the person to press Enter when the bench
is set; ``stop`` stops the phase. The frame's time taken is the capture's clock.
"""
from __future__ import annotations

import time
from typing import Callable, Optional

import numpy as np

from ...camera import TrackingError
from ..photos import Photo, frame_photo
from .folder import STOP_WORDS

DEVICE_FLUSH = 4


def _cv2():
    try:
        import cv2
    except ImportError as exc:
        raise ValueError("the opencv camera needs OpenCV: pip install 'clnet[camera]' "
                         "(opencv-python-headless)") from exc
    return cv2


def opencv(*, ask: Callable[[str], str], tell: Callable[[str], None], device: str = "0",
           flush: Optional[str] = None, **unknown: str) -> "OpenCVCamera":
    if unknown:
        raise ValueError(f"opencv camera: unknown option {sorted(unknown)[0]!r} (device, flush)")
    source = int(device) if device.strip().isdigit() else device
    try:
        n_flush = int(flush) if flush is not None else (DEVICE_FLUSH if isinstance(source, int) else 0)
    except ValueError:
        raise ValueError(f"opencv camera: flush={flush!r} is not a count") from None
    if n_flush < 0:
        raise ValueError(f"opencv camera: flush={flush!r} is not a count >= 0")
    return OpenCVCamera(source, ask, tell, n_flush)


class OpenCVCamera:
    def __init__(self, source, ask: Callable[[str], str], tell: Callable[[str], None], flush: int = 0) -> None:
        cv2 = _cv2()
        self.cap = cv2.VideoCapture(source)
        if not self.cap.isOpened():
            raise ValueError(f"opencv camera: cannot open device {source!r} (unplugged, in use, or no such file)")
        self.source, self.ask, self.tell, self.flush, self.count = source, ask, tell, int(flush), 0

    def __call__(self, setting) -> Photo:
        try:
            answer = self.ask(f"{setting.name}: set as above, then Enter to take the photo (camera "
                              f"{self.source}): ").strip()
        except EOFError:
            raise TrackingError(f"{setting.name}: no photo (end of input)") from None
        if answer.lower() in STOP_WORDS:
            raise TrackingError(f"{setting.name}: the operator stopped ({answer!r})")
        for _ in range(self.flush):
            self.cap.grab()
        ok, bgr = self.cap.read()
        taken = time.time()
        if not ok or bgr is None:
            raise TrackingError(f"camera {self.source}: no frame for {setting.name} (unplugged, or the end of "
                                f"the video after {self.count} frames)")
        self.count += 1
        rgb = np.ascontiguousarray(bgr[:, :, 2::-1])  # OpenCV's BGR -> the tracker's RGB
        return frame_photo(rgb, f"camera {self.source} frame {self.count} ({setting.name})", taken)

    def close(self) -> None:
        self.cap.release()
