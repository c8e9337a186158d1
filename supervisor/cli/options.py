"""Argument types and closed option sets of the command line, checked by the parser (exit 2,
one line) before anything starts. Each closed set comes from its one registry; every
module here is light (no numpy, no zenoh), so `clnet --help` stays fast."""
from __future__ import annotations

import argparse
import math
from physics_server.methods import CHOICES as SOLVERS  # noqa: F401  (re-exported: the parsers' choices)

LEARNED = ("L", "k", "both")  # what an edge learns (physics_server.scenes.model.DOFS)
TRANSPORTS = ("inproc", "zenoh")  # in process (the reference path), or every component a process on Zenoh
NOISE_PRESETS = ("lab",)  # a scene's measured lab sensor noise (its defaults.noise)


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    value = _number(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    value = _number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def unit_interval(text: str) -> float:
    """A number in (0, 1] (the nudge eta)."""
    value = _number(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return value


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return value


def noise(text: str) -> object:
    """A sensor noise sigma >= 0 in scene length units, or a preset name (NOISE_PRESETS)."""
    if text in NOISE_PRESETS:
        return text
    try:
        return non_negative_float(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(
            f"expected a sigma >= 0 or one of {', '.join(NOISE_PRESETS)}, got {text!r}") from None


def add_scene_argument(parser: argparse.ArgumentParser) -> None:
    """The scene, spelled the same way for every component: ``SCENE`` or ``--scene SCENE``."""
    parser.add_argument("scene", nargs="?", help="scene name (see `clnet scene list`) or scene file")
    parser.add_argument("--scene", dest="scene_option", metavar="SCENE", help="the same, as an option")


def resolve_scene(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``args.scene`` from either spelling; a parser error (exit 2) if none or two differ."""
    given = [s for s in (args.scene, getattr(args, "scene_option", None)) if s is not None]
    if not given:
        parser.error("a scene is needed: SCENE or --scene SCENE")
    if len(set(given)) > 1:
        parser.error(f"two scenes given: {given[0]!r} and --scene {given[1]!r}")
    args.scene = given[0]

