"""The bench's part of a run record: every measurement's frame and fitted markers.

``<dir>/measurements.jsonl``: one JSON line per measurement (index, step, check, name, task,
phase, the setting's held coordinates, nodes, joints, marker pixels, calibration, tracker
diagnostics, the L the agents had reported, and in a rehearsal the true node positions);
``<dir>/frames/NNNN-step-S-PHASE.png`` the frame (``check`` for ``step`` in the evaluations
between steps; ``.npy`` when Pillow is missing).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from .bench import Measurement, Setting

LINES = "measurements.jsonl"


def _list(a) -> Optional[list]:
    return None if a is None else np.asarray(a, float).tolist()


class LabRecord:
    def __init__(self, directory) -> None:
        self.dir = Path(directory)
        self.count = 0

    def write(self, setting: Setting, m: Measurement, L: list) -> dict:
        self.count += 1
        self.dir.mkdir(parents=True, exist_ok=True)
        frame_file = None
        if m.frame is not None:
            frames = self.dir / "frames"
            frames.mkdir(exist_ok=True)
            stem = f"{self.count:04d}-{'check' if setting.check else 'step'}-{setting.step}-{setting.phase}"
            try:
                from ..camera.image import write_image
                write_image(frames / f"{stem}.png", m.frame)
                frame_file = f"frames/{stem}.png"
            except Exception:  # Pillow missing (the camera extra): keep the pixels anyway
                np.save(frames / f"{stem}.npy", np.asarray(m.frame))
                frame_file = f"frames/{stem}.npy"
        line = {"index": self.count, "step": setting.step, "check": setting.check, "name": setting.name,
                "task": setting.task, "phase": setting.phase,
                "eta": setting.eta, "source": m.source, "measured": m.name, "frame": frame_file,
                "held": [{"node": h.node, "axis": h.axis, "value": h.value, "kind": h.kind, "bench": h.bench}
                         for h in setting.held],
                "nodes": _list(m.nodes), "joints": _list(m.joints), "marker_px": _list(m.marker_px),
                "calibration": m.calibration, "diagnostics": m.diagnostics, "L": list(L),
                "truth": _list(m.truth)}
        with open(self.dir / LINES, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(line) + "\n")
        return line


def tracker_error(lines) -> Optional[dict]:
    """Largest and RMS distance of the measured nodes from the truth over the record's lines
    that know it (a rehearsal), non-frame nodes only; None if none does."""
    d = []
    for line in lines:
        if line.get("truth") is None:
            continue
        diff = np.asarray(line["nodes"], float) - np.asarray(line["truth"], float)
        d.extend(np.linalg.norm(diff, axis=1)[np.any(np.abs(diff) > 0, axis=1)].tolist())
    if not d:
        return None
    a = np.asarray(d)
    return {"max": float(a.max()), "rms": float(np.sqrt(np.mean(a ** 2))), "n": int(a.size)}
