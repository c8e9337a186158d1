"""Scenes: networks with their learning problems, as data (JSON files, docs/SCENES.md).

``load_scene(name_or_path, size=None, seed=None)`` takes a built-in scene name or a scene
file. ``size`` and ``seed`` follow one rule: for the generated scenes (``random``,
``random-3d``) they make the network (about ``size`` edges, drawn from ``seed``); for every other scene ``size`` is
refused and ``seed`` draws the initial L (``initial_L``), so the loaded scene is the start
of the run ``clnet train NAME --seed S`` makes.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Union

from ..errors import SceneError
from .format import dumps_scene, read_scene_file, scene_from_dict, scene_to_dict, write_scene_file
from .initial import initial_L
from .model import Scene, Task

__all__ = ["Scene", "Task", "load_scene", "list_scenes", "initial_L", "scene_to_dict",
           "scene_from_dict", "read_scene_file", "write_scene_file", "dumps_scene", "SCENES",
           "build_scene"]


def _motion_divider(size, seed):
    from . import motion_divider
    return motion_divider.build()


def _symmetry(size, seed):
    from . import symmetry
    return symmetry.build_lab()


def _symmetry_sim(size, seed):
    from . import symmetry
    return symmetry.build_sim()


def _nonlinear39(size, seed):
    # The generator's output for seed 0, stored as data: the network must not change when a
    # solver's internals do (the generator's accept/reject tests call relax).
    # Regenerate with nonlinear39.build(seed) and write_scene_file (docs/SCENES.md).
    return read_scene_file(Path(__file__).with_name("data") / "nonlinear-39.json")


def _random(size, seed):
    from . import random_scene
    return random_scene.build(size, seed)


def _random3d(size, seed):
    from . import random3d
    return random3d.build(size, seed)


# name -> (builder(size, seed), takes size and seed itself, one-line description)
SCENES: dict[str, tuple[Callable, bool, str]] = {
    "motion-divider": (_motion_divider, False,
                       "1-D, lab units: two springs in series, learn y1 = y2/2 + a (paper Sec. III)"),
    "symmetry": (_symmetry, False,
                 "2-D, lab units: 5-edge network in a 45 x 40 cm frame learns left-right symmetry"),
    "symmetry-sim": (_symmetry_sim, False,
                     "2-D, simulation units (k = 1, L in [0.5, 1]): the symmetry network"),
    "nonlinear-39": (_nonlinear39, False,
                     "2-D, lab units: 39 nodes, 59 edges, 8 tunable, nonlinear, two allostery tasks"),
    "random": (_random, True,
               "2-D generated network of about --size N edges from --seed S, one allostery task"),
    "random-3d": (_random3d, True,
                  "3-D generated network of about --size N edges from --seed S, one 3-D allostery task"),
}


def list_scenes() -> list[tuple[str, str]]:
    """(name, description) of every built-in scene."""
    return [(name, entry[2]) for name, entry in SCENES.items()]


def build_scene(name: str, size: Optional[int] = None, seed: Optional[int] = None) -> Scene:
    """A built-in scene by name (see ``load_scene`` for size and seed)."""
    if name not in SCENES:
        raise SceneError(f"scene: unknown scene {name!r} (built-in: {', '.join(SCENES)})")
    builder, generated, _ = SCENES[name]
    if generated:
        return builder(size, seed)
    return _seeded(builder(None, None), size, seed)


def _seeded(scene: Scene, size: Optional[int], seed: Optional[int]) -> Scene:
    if size is not None:
        raise SceneError(f"size: scene {scene.name!r} has a fixed size (only 'random' and 'random-3d' take --size)")
    return scene if seed is None else scene.with_L(initial_L(scene, seed))


def load_scene(name_or_path: Union[str, Path], size: Optional[int] = None,
               seed: Optional[int] = None) -> Scene:
    """A built-in scene by name, or a scene file by path."""
    text = str(name_or_path)
    if text in SCENES:
        return build_scene(text, size, seed)
    path = Path(text)
    if path.is_file():
        return _seeded(read_scene_file(path), size, seed)
    if path.suffix == ".json" or "/" in text:
        raise SceneError(f"{text}: no such scene file")
    raise SceneError(f"scene: unknown scene {text!r} and no such file (built-in: {', '.join(SCENES)})")
