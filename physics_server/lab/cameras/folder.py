"""The ``folder`` camera: the person takes the photo with any camera and gives its file.

Each phase asks for the photo's path; Enter takes the newest image that appeared in
``photos=DIR`` since about the question (a camera or phone saving into a synced folder).
``stop`` (or ``q``, ``quit``) or the end of input stops the phase.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Optional

from ...camera import TrackingError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
STOP_WORDS = ("stop", "q", "quit")


def folder(*, ask: Callable[[str], str], tell: Callable[[str], None], photos: Optional[str] = None,
           **unknown: str) -> "FolderCamera":
    if unknown:
        raise ValueError(f"folder camera: unknown option {sorted(unknown)[0]!r} (photos=DIR)")
    if photos is not None and not Path(photos).is_dir():
        raise ValueError(f"folder camera: photos={photos!r} is not a directory")
    return FolderCamera(ask, tell, photos)


class FolderCamera:
    def __init__(self, ask: Callable[[str], str], tell: Callable[[str], None], photos: Optional[str] = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.ask, self.tell, self.photos, self.clock = ask, tell, photos, clock

    def __call__(self, setting) -> str:
        asked = self.clock()
        hint = f" (Enter: the newest photo in {self.photos})" if self.photos else ""
        while True:
            try:
                answer = self.ask(f"{setting.name}: set as above, take the photo, then type its file{hint}: ").strip()
            except EOFError:
                raise TrackingError(f"{setting.name}: no photo (end of input)") from None
            if answer.lower() in STOP_WORDS:
                raise TrackingError(f"{setting.name}: the operator stopped ({answer!r})")
            if answer:
                return answer
            if self.photos:
                newest = newest_image(self.photos, asked - 1.0)
                if newest is not None:
                    return str(newest)
            self.tell("  no photo given" + (f" and none new in {self.photos}" if self.photos else ""))


def newest_image(directory: str, since: float) -> Optional[Path]:
    """The image file of ``directory`` modified last, if at or after ``since`` (epoch s)."""
    files = [f for f in Path(directory).iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.stat().st_mtime >= since]
    return max(files, key=lambda f: f.stat().st_mtime) if files else None
