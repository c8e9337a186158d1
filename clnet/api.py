"""The front door: ``load_scene``, ``train``, ``relax``, each the CLI command of that name
called from Python. The keyword options are the command's own (clnet.options reads them
from its parser); the run goes through the command's code, in process or over the bus
(``transport="zenoh"``: the same launcher, processes and per-run security as `clnet train
--transport zenoh`), and the result is read back from the record it wrote."""
from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator, Mapping, Union

from clnet.options import Command, command
from clnet.results import RelaxResult, TrainResult

SceneLike = Union[str, "os.PathLike[str]", Mapping, Any]  # a name, a path, a scene dict or a Scene

# CLI options about the terminal or another entry point: the API returns its result instead
TERMINAL = ("json", "quiet", "resume", "help", "watch")  # a notebook call returns: no page kept up after the run


@lru_cache(maxsize=None)
def train_command() -> Command:
    from supervisor.cli import cmd_train
    return command("train", cmd_train.add_parser, skip=TERMINAL)


@lru_cache(maxsize=None)
def relax_command() -> Command:
    from supervisor.cli import cmd_relax
    return command("relax", cmd_relax.add_parser, skip=TERMINAL)


@lru_cache(maxsize=None)
def scene_command() -> Command:
    from supervisor.cli import cmd_scene
    return command("scene", cmd_scene.add_parser, path=("export",), skip=TERMINAL)


def scene_from_dict(d: Mapping):
    """A Scene from a plain dict in the scene-file format (docs/SCENES.md); SceneError
    (a ValueError) names the bad field."""
    from physics_server.scenes import scene_from_dict as build
    return build(d)


def load_scene(name_or_path: SceneLike, **options: Any):
    """A scene by built-in name (`clnet scene list`), file path or plain dict, with the
    options of `clnet scene export` (size, seed, variant, learn)."""
    from supervisor.cli import cmd_scene
    if isinstance(name_or_path, Mapping) and not options:
        return scene_from_dict(name_or_path)
    with _scene_file(name_or_path, fix_L=False) as name:  # a seed given here draws from the scene's rule
        args = scene_command().parse(name, options)
        return cmd_scene.load(args)


def train(scene: SceneLike, **options: Any) -> TrainResult:
    """`clnet train SCENE --OPTION VALUE ...` (``steps=5`` for ``--steps 5``, ``no_quantize=True``
    for ``--no-quantize``, ``transport="zenoh"`` for a bus run). A Scene object or dict is
    trained from its L as it stands. The record goes where the CLI puts it (``out=``, else a
    new directory under ./runs); ``no_record=True`` keeps none. Bad input raises at once."""
    if _is_built(scene) and options.get("size") is not None:
        raise ValueError("clnet.train(): size: the scene is built already (give size to clnet.load_scene)")
    with _scene_file(scene) as name, tempfile.TemporaryDirectory(prefix="clnet-api-") as scratch:
        args = train_command().parse(name, options)
        keep = not args.no_record
        if not keep:  # the result is read from a record: a scratch one, gone after
            args.no_record, args.out, args.force = False, str(Path(scratch) / "record"), False
        with _charts_drawn(keep):  # a scratch record's charts would be drawn for no one
            code, printed = _quietly(args.run, args)
        summary, rows = _read_record(args.out, code, printed)
        if not keep:
            summary["record"] = None  # the scratch record is gone with this call
        said = printed[0] or printed[1]  # (the temporal rule reports on stderr)
        report = "".join(line for line in said.splitlines(True) if keep or scratch not in line)
        return TrainResult.from_summary(summary, rows, Path(args.out) if keep else None, code, report)


def relax(scene: SceneLike, **options: Any) -> RelaxResult:
    """`clnet relax SCENE --json` with its options (task, task_set, state, eta, solver, fmax,
    size, seed, variant); ValueError for bad input or a scene the solvers refuse."""
    with _scene_file(scene) as name:
        args = relax_command().parse(name, options)
        args.json = True
        code, printed = _quietly(args.run, args)
    if code == 2:
        raise ValueError(_said(printed[1], "clnet relax"))
    return RelaxResult.from_report(json.loads(printed[0].strip().splitlines()[-1]))


def _is_built(scene: Any) -> bool:
    return not isinstance(scene, (str, os.PathLike))


@contextlib.contextmanager
def _scene_file(scene: SceneLike, fix_L: bool = True) -> Iterator[str]:
    """A name or path as it is; a Scene or dict written to a scene file for the command (and,
    over the bus, its physics server) to read; with ``fix_L`` its L fixed as it stands (the
    command's seed then draws no other start)."""
    if not _is_built(scene):
        yield str(scene)
        return
    from physics_server.scenes import write_scene_file
    built = scene_from_dict(scene) if isinstance(scene, Mapping) else scene
    if fix_L:
        variants = {"variants": built.initial["variants"]} if "variants" in built.initial else {}
        built = replace(built, initial={"method": "fixed", **variants})
    with tempfile.TemporaryDirectory(prefix="clnet-scene-") as folder:
        path = Path(folder) / f"{built.name}.json"
        write_scene_file(built, path)
        yield str(path)


@contextlib.contextmanager
def _charts_drawn(drawn: bool) -> Iterator[None]:
    """The command's charts switched off (its CLNET_CHARTS, inherited by a bus run's
    supervisor) for the call, unless ``drawn``."""
    from supervisor.cli.cmd_train import CHARTS_ENV
    before = os.environ.get(CHARTS_ENV)
    if not drawn:
        os.environ[CHARTS_ENV] = "0"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(CHARTS_ENV, None)
        else:
            os.environ[CHARTS_ENV] = before


def _quietly(run, args) -> tuple[int, tuple[str, str]]:
    """The command's exit status and what it printed (stdout, stderr), kept from the terminal."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = int(run(args) or 0)
    return code, (out.getvalue(), err.getvalue())


def _said(text: str, prefix: str) -> str:
    """The command's one-line refusal, without its ``clnet train:`` prefix."""
    lines = [line for line in text.splitlines() if line.strip()]
    line = next((x for x in lines if x.startswith(prefix + ":")), lines[-1] if lines else "refused")
    return line[len(prefix) + 1:].strip() if line.startswith(prefix + ":") else line


def _read_record(out: str, code: int, printed: tuple[str, str]) -> tuple[dict, list]:
    from supervisor.runtime.record import read_steps, read_summary
    summary = read_summary(out) if out and Path(out).is_dir() else None
    if code == 2 or summary is None:
        if code == 130:
            raise KeyboardInterrupt
        raise ValueError(_said(printed[1], "clnet train"))
    return summary, read_steps(out)
