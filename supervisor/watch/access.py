"""How to watch a bus run, kept with its record: ``<record>/watch/``.

A bus run started by ``clnet train --transport zenoh`` writes, beside its record,

- ``watch/observer.json5``: the observer's Zenoh configuration (its own user and password,
  the router's endpoint): it may only subscribe (supervisor/security/policy.py);
- ``watch/bus.json``: the run id, that endpoint, and the scene options the network is
  drawn from (scene, seed, size).

The directory is 0700 and its files 0600 (security/files.py): readable by the user only.
``clnet watch --record DIR`` reads them: while the run goes it joins the bus as that
observer; once the record's summary is written it replays the record alone (the run's
router is gone by then). No zenoh here.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from supervisor.runtime.record import STEPS_FILE, SUMMARY_FILE

WATCH_DIR = "watch"
OBSERVER_FILE = "observer.json5"
BUS_FILE = "bus.json"


@dataclass(frozen=True)
class BusAccess:
    """What ``clnet watch`` needs to join a run's bus: its id, the observer's configuration
    file, the router's endpoint (for messages) and the scene to draw."""

    run: str
    config: Path
    endpoint: str
    scene: Optional[str] = None
    seed: Optional[int] = None
    size: Optional[int] = None


def keep(record_dir: str | Path, policy, endpoint: str, scene: Optional[str] = None,
         seed: Optional[int] = None, size: Optional[int] = None) -> Path:
    """Write ``<record_dir>/watch/`` for the run of ``policy`` (a security.policy.RunPolicy)
    whose router listens at ``endpoint``; the observer's configuration file's path."""
    from supervisor.security.files import private_dir, write_client, write_json
    from supervisor.security.policy import OBSERVER
    folder = private_dir(Path(record_dir) / WATCH_DIR)
    config = write_client(folder, policy, OBSERVER, [endpoint])
    write_json(folder / BUS_FILE, {"run": policy.run, "endpoint": endpoint, "scene": scene, "seed": seed,
                                   "size": size})
    return config


def read(record_dir: str | Path) -> Optional[BusAccess]:
    """The run's bus access kept in ``record_dir`` (None: an in-process run's record, or one
    written without it). A file that is there but unreadable raises ``ValueError``/``OSError``."""
    folder = Path(record_dir) / WATCH_DIR
    if not (folder / BUS_FILE).exists():
        return None
    data = json.loads((folder / BUS_FILE).read_text(encoding="utf-8"))
    if not isinstance(data, dict) or not isinstance(data.get("run"), str):
        raise ValueError(f"{folder / BUS_FILE}: no run id")
    return BusAccess(data["run"], folder / OBSERVER_FILE, str(data.get("endpoint", "")),
                     _opt(data, "scene", str), _opt(data, "seed", int), _opt(data, "size", int))


def _opt(data: dict, name: str, kind: type):
    value = data.get(name)
    return value if isinstance(value, kind) and not isinstance(value, bool) else None


def finished(record_dir: str | Path) -> bool:
    """The record holds this run's summary: the supervisor writes it after the last step (a
    summary older than the steps file is an earlier run's)."""
    folder = Path(record_dir)
    try:
        summary = (folder / SUMMARY_FILE).stat().st_mtime_ns
    except OSError:
        return False
    try:
        return summary >= (folder / STEPS_FILE).stat().st_mtime_ns
    except OSError:
        return True


def command(record_dir: str | Path) -> str:
    """The command that watches the run recorded in ``record_dir`` (during and after it)."""
    return f"clnet watch --record {record_dir}"


def bus_command(run: str, config: str | Path) -> str:
    """The command that watches a run without a record (while it runs: its router goes with it)."""
    return f"clnet watch {run} --config {config}"
