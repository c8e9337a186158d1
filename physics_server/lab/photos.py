"""A phase's photo as the bench trusts it: complete, and new.

``Photo`` is a frame with what identifies it: the SHA-256 of its content (the file's bytes,
or a captured frame's pixels) and when it was taken (the file's modification time, or the
capture's clock). ``PhotoLedger`` remembers the photos earlier phases used and refuses one
again (same content) or one older than the newest of them (a stale file typed in or left
in the folder). ``load_photo`` reads a file that may still be being written: it waits until
its size stays the same over one poll and its bytes decode as an image.
"""
from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Union

import numpy as np

from ..camera import TrackingError
from ..camera.image import decode_image

POLL_S = 0.2         # between two looks at a growing file
COMPLETE_S = 10.0    # a file still growing (or not decodable) after this long is refused


class Retake(TrackingError):
    """A photo the bench does not trust; the message says why. The person takes it again."""


@dataclass(frozen=True, eq=False)
class Photo:
    """A frame (H x W x 3 uint8), its name, content digest and time taken (epoch seconds;
    None when unknown, e.g. an array handed in by a program)."""

    frame: np.ndarray
    name: str
    digest: str
    taken: Optional[float] = None


def frame_photo(frame: np.ndarray, name: str, taken: Optional[float] = None) -> Photo:
    """A photo of a frame in memory (a camera's capture); its digest is of the pixels."""
    frame = np.ascontiguousarray(frame)
    return Photo(frame, name, hashlib.sha256(frame.tobytes()).hexdigest(), taken)


def load_photo(path: Union[str, Path], *, poll_s: float = POLL_S, complete_s: float = COMPLETE_S,
               sleep: Callable[[float], None] = time.sleep) -> Photo:
    """The photo in ``path`` once the file is complete: its size unchanged over one poll
    and its bytes an image. ``TrackingError`` if it is missing, or still not complete after
    ``complete_s`` seconds (the last reason said)."""
    path = Path(path)
    polls = max(1, int(round(complete_s / poll_s)))
    size, why = _size(path), "no poll yet"
    for _ in range(polls):
        sleep(poll_s)
        now = _size(path)
        if now != size or now == 0:
            size, why = now, f"still growing ({now} bytes)"
            continue
        data = path.read_bytes()
        if len(data) != size:
            size, why = len(data), f"still growing ({len(data)} bytes)"
            continue
        try:
            frame = decode_image(data, str(path))
        except TrackingError as exc:
            why = f"not a complete image yet ({exc})"
            continue
        return Photo(frame, str(path), hashlib.sha256(data).hexdigest(), path.stat().st_mtime)
    raise TrackingError(f"{path}: not complete after {complete_s:g} s: {why}")


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except FileNotFoundError:
        raise TrackingError(f"{path}: unreadable image: no such file") from None


class PhotoLedger:
    """The photos earlier phases used, by content digest, with the newest time taken."""

    def __init__(self) -> None:
        self._used: dict[str, str] = {}          # digest -> the setting that used it
        self._newest: Optional[tuple[float, str]] = None

    def check(self, photo: Photo) -> None:
        """Raise ``Retake`` if ``photo`` is one an earlier phase used, or older than it."""
        if photo.digest in self._used:
            raise Retake(f"{photo.name}: not a new photo: the same picture as the one {self._used[photo.digest]} "
                         f"used")
        if photo.taken is not None and self._newest is not None and photo.taken <= self._newest[0]:
            raise Retake(f"{photo.name}: not a new photo: taken {_stamp(photo.taken)}, not after the photo "
                         f"{self._newest[1]} used ({_stamp(self._newest[0])})")

    def use(self, photo: Photo, setting_name: str) -> None:
        self._used[photo.digest] = setting_name
        if photo.taken is not None and (self._newest is None or photo.taken > self._newest[0]):
            self._newest = (photo.taken, setting_name)


def _stamp(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t)) + f".{int((t % 1) * 1000):03d}"
