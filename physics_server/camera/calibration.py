"""The camera's map between scene coordinates and pixels, fitted or read from a file.

Pixels are (column, row) with the centre of the top-left pixel at (0, 0); rows grow
downwards, so a camera facing the network sees scene y (up) mirrored. A calibration is
the affine map

    pixel = A @ [x, y, 1]        (A: 2 x 3, scene units -> pixels)

A similarity is the special case A[:, :2] = scale R(rotation) diag(1, -1) (``mirror_y``,
the front-facing camera) or scale R(rotation) (not mirrored). With a ``lens`` (lens.py:
intrinsics and distortion, found from checkerboard photos) the affine map gives the ideal
pixel and the lens the recorded one: pixel = lens.distort(A @ [x, y, 1]).

The file format (JSON) is documented in docs/LAB.md ("The calibration file"): version 1 is
the affine map alone (a matrix, or scale, rotation_deg, offset, mirror_y); version 2 adds
a "lens" object, and a version 2 file may hold the lens alone (``read_calibration`` then
returns the ``Lens``: the affine map is found in each photo, through the lens).
``write_calibration`` writes the matrix form plus scale and rotation for reading by eye.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np

from .errors import TrackingError
from .lens import Lens, lens_from_dict

FORMAT, VERSION, LENS_VERSION = "clnet-calibration", 1, 2


@dataclass(frozen=True, eq=False)
class Calibration:
    """Scene -> pixel affine map ``matrix`` (2 x 3), through ``lens`` if any; see the module docstring."""

    matrix: np.ndarray
    lens: Optional[Lens] = None

    def __post_init__(self) -> None:
        m = np.array(self.matrix, float)
        if m.shape != (2, 3) or not np.all(np.isfinite(m)) or abs(np.linalg.det(m[:, :2])) < 1e-12:
            raise TrackingError(f"calibration: expected an invertible finite 2 x 3 matrix, got {self.matrix!r}")
        object.__setattr__(self, "matrix", m)

    @classmethod
    def similarity(cls, scale: float, rotation_deg: float = 0.0, offset=(0.0, 0.0),
                   mirror_y: bool = True) -> "Calibration":
        t = np.radians(rotation_deg)
        rs = scale * np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
        if mirror_y:
            rs = rs @ np.diag([1.0, -1.0])
        return cls(np.column_stack([rs, np.asarray(offset, float)]))

    @property
    def scale(self) -> float:
        """Pixels per scene unit (geometric mean of the two axes)."""
        return float(np.sqrt(abs(np.linalg.det(self.matrix[:, :2]))))

    @property
    def mirror_y(self) -> bool:
        return bool(np.linalg.det(self.matrix[:, :2]) < 0)

    @property
    def rotation_deg(self) -> float:
        a = self.matrix[:, 0]  # image of the scene's x axis: rotation is its angle
        return float(np.degrees(np.arctan2(a[1], a[0])))

    def to_pixel(self, xy) -> np.ndarray:
        xy = np.asarray(xy, float)
        ideal = xy @ self.matrix[:, :2].T + self.matrix[:, 2]
        return ideal if self.lens is None else self.lens.distort(ideal)

    def to_scene(self, px) -> np.ndarray:
        px = np.asarray(px, float)
        ideal = px if self.lens is None else self.lens.undistort(px)
        return np.linalg.solve(self.matrix[:, :2], (ideal - self.matrix[:, 2]).T).T

    def to_dict(self) -> dict:
        out = {"format": FORMAT, "version": VERSION if self.lens is None else LENS_VERSION,
               "matrix": self.matrix.tolist(), "scale": self.scale, "rotation_deg": self.rotation_deg,
               "mirror_y": self.mirror_y}
        if self.lens is not None:
            out["lens"] = self.lens.to_dict()
        return out


def fit_calibration(scene_xy, pixel_xy, model: str = "similarity", mirror_y: bool = True) -> Calibration:
    """Least-squares scene -> pixel map through point pairs (similarity: >= 2, affine: >= 3)."""
    z, p = np.asarray(scene_xy, float), np.asarray(pixel_xy, float)
    if model == "affine":
        if len(z) < 3:
            raise TrackingError(f"calibration: an affine fit needs 3 points, got {len(z)}")
        design = np.column_stack([z, np.ones(len(z))])
        return Calibration(np.linalg.lstsq(design, p, rcond=None)[0].T)
    if model != "similarity":
        raise TrackingError(f"calibration: unknown model {model!r} (similarity or affine)")
    if len(z) < 2:
        raise TrackingError(f"calibration: a similarity fit needs 2 points, got {len(z)}")
    # complex form: p = c w + t with w = conj(z) when mirrored; closed-form least squares
    w = z[:, 0] + 1j * z[:, 1]
    w = np.conj(w) if mirror_y else w
    q = p[:, 0] + 1j * p[:, 1]
    wc, qc = w - w.mean(), q - q.mean()
    c = np.vdot(wc, qc) / np.vdot(wc, wc).real
    t = q.mean() - c * w.mean()
    return Calibration.similarity(abs(c), np.degrees(np.angle(c)), (t.real, t.imag), mirror_y)


def calibration_from_dict(d: dict, where: str = "calibration") -> Union[Calibration, Lens]:
    """A ``Calibration``, or the ``Lens`` alone of a lens-only (version 2) object."""
    if not isinstance(d, dict) or d.get("format", FORMAT) != FORMAT:
        raise TrackingError(f"{where}: not a {FORMAT} object")
    version = d.get("version", VERSION)
    if version not in (VERSION, LENS_VERSION):
        raise TrackingError(f"{where}: version {version!r} not supported (expected {VERSION} or {LENS_VERSION})")
    if "lens" in d and version != LENS_VERSION:
        raise TrackingError(f"{where}: a lens needs version {LENS_VERSION} (a version {version} reader would "
                            f"ignore it)")
    lens = lens_from_dict(d["lens"], f"{where}: lens") if "lens" in d else None
    if lens is not None and "matrix" not in d and "scale" not in d:
        return lens
    try:
        if "matrix" in d:
            return Calibration(np.array(d["matrix"], float), lens)
        cal = Calibration.similarity(float(d["scale"]), float(d.get("rotation_deg", 0.0)),
                                     np.array(d["offset"], float).reshape(2), bool(d.get("mirror_y", True)))
        return Calibration(cal.matrix, lens)
    except KeyError as exc:
        raise TrackingError(f"{where}: missing field {exc.args[0]!r} (need matrix, or scale and offset)") from exc
    except (TypeError, ValueError) as exc:
        if isinstance(exc, TrackingError):
            raise TrackingError(f"{where}: {exc}") from exc
        raise TrackingError(f"{where}: bad value ({exc})") from exc


def read_calibration(path: Union[str, Path]) -> Union[Calibration, Lens]:
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise TrackingError(f"calibration file {path}: cannot read it ({exc})") from exc
    return calibration_from_dict(d, f"calibration file {path}")


def write_calibration(path: Union[str, Path], calibration: Union[Calibration, Lens]) -> None:
    if isinstance(calibration, Lens):
        d = {"format": FORMAT, "version": LENS_VERSION, "lens": calibration.to_dict()}
    else:
        d = calibration.to_dict()
    Path(path).write_text(json.dumps(d) + "\n")
