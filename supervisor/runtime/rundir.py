"""A bus run's directories: who owns them, where the router's socket goes, what a killed run left.

A run's work directory (``clnet-<run>-*`` in the temp dir: security/, logs/, the socket)
holds ``owner.json``: the launcher's pid and start time, each child's, and any other
directory of the run (a short socket directory). A directory whose owner is dead, or whose
pid now names a younger process, is a killed run's: ``sweep`` stops what of it still runs
and removes it. Nothing else is ever touched: no owner file, another user's, or a live owner.

The router's Unix socket must fit ``sockaddr_un`` (108 bytes on Linux, the last a NUL).
Zenoh's ``unixsock-stream`` takes file paths only (a name in Linux's abstract namespace is
taken as a file name: its listener opens ``<path>.lock`` and reads the bound path back), so a
run whose temp dir is too long gets a short private directory of its own (``socket_path``).
There is no fall-back to TCP.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import tempfile
from pathlib import Path
from typing import Iterable, Optional

from edge_agent.bus import lifeline

OWNER_FILE = "owner.json"
PREFIX = "clnet-"
SOCKET_NAME = "router.sock"
SUN_PATH_MAX = 107  # bytes of a socket path, without the NUL that ends it


class RunDirError(Exception):
    """No usable place for a run's socket."""


def process_start(pid: int) -> Optional[int]:
    """When ``pid`` started (clock ticks since boot, /proc/PID/stat field 22); None if it is
    not running or there is no /proc. Tells a process from a later one given its pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after the command name, which may hold spaces
    return int(fields[19]) if len(fields) > 19 and fields[0] != "Z" else None


def same_process(pid: int, start: Optional[int]) -> bool:
    """Whether ``pid`` still names the process recorded with ``start``."""
    now = process_start(pid)
    if now is not None:
        return start is None or now == start
    if Path("/proc/self/stat").exists():
        return False  # /proc works and has no such process
    return lifeline.alive(pid)  # no /proc: the pid alone, which may have been recycled


def boot_id() -> Optional[str]:
    """This boot's id (Linux): start times count from boot, so they compare only within one."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return None


def _entry(pid: int) -> list:
    return [pid, process_start(pid)]


def this_boot(data: dict) -> bool:
    """Whether the record was written since this machine last booted (else all it names is dead)."""
    return data.get("boot") == boot_id()


def claim(directory: Path, own: bool = True) -> None:
    """Record this process as the owner of ``directory``. ``own``: the run made it, so its
    end removes it (not so for a directory a caller gave, which keeps its files)."""
    _write(directory, {"owner": _entry(os.getpid()), "boot": boot_id(), "own": bool(own), "children": {},
                       "also": []})


def read_owner(directory: Path) -> Optional[dict]:
    try:
        data = json.loads((Path(directory) / OWNER_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("owner"), list) else None


def add_child(directory: Path, name: str, pid: int) -> None:
    data = read_owner(directory)
    if data is not None:
        data["children"][name] = _entry(pid)
        _write(directory, data)


def add_also(directory: Path, other: Path) -> None:
    data = read_owner(directory)
    if data is not None:
        data["also"] = sorted(set(data.get("also", [])) | {str(other)})
        _write(directory, data)


def _write(directory: Path, data: dict) -> None:
    path = Path(directory) / OWNER_FILE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data), encoding="utf-8")
    os.replace(tmp, path)  # a reader sees the old record or the new one, never half


def children(data: dict) -> dict[str, tuple[int, Optional[int]]]:
    return {name: (int(e[0]), e[1]) for name, e in data.get("children", {}).items()}


def live_children(data: dict) -> list[int]:
    return [pid for pid, start in children(data).values() if same_process(pid, start)]


def kill_children(data: dict) -> None:
    """SIGKILL what is left of a run: each child leads its own group, signalled by its pid
    (only a child whose start time was recorded and still matches, in this boot: never a
    recycled pid)."""
    if not this_boot(data):
        return
    for pid, start in children(data).values():
        if start is None or not same_process(pid, start):
            continue
        try:
            os.killpg(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass


def remove(directory: Path, data: Optional[dict] = None) -> None:
    """Remove the other directories a run's owner file names, and the run's directory if
    the run made it."""
    data = data if data is not None else read_owner(directory)
    for other in (data or {}).get("also", []):
        shutil.rmtree(other, ignore_errors=True)
    if (data or {}).get("own", True):
        shutil.rmtree(directory, ignore_errors=True)


def abandoned(directory: Path) -> Optional[dict]:
    """The owner record of ``directory`` if it is this user's and its owner is dead."""
    try:
        if not directory.is_dir() or directory.stat().st_uid != os.getuid():
            return None
    except OSError:
        return None
    data = read_owner(directory)
    if data is None:
        return None
    pid, start = data["owner"][0], data["owner"][1]
    return None if this_boot(data) and same_process(int(pid), start) else data


def sweep(bases: Iterable[Path]) -> list[Path]:
    """Remove every killed run's directory under ``bases`` (stopping what of it still runs)."""
    swept = []
    for base in dict.fromkeys(Path(b) for b in bases):
        try:
            candidates = sorted(base.glob(f"{PREFIX}*"))
        except OSError:
            continue
        for directory in candidates:
            data = abandoned(directory)
            if data is not None:
                kill_children(data)
                remove(directory, data)
                swept.append(directory)
    return swept


def short_bases() -> list[Path]:
    """Where a short socket directory may go: $XDG_RUNTIME_DIR (the user's own, mode 0700),
    then every temp directory tempfile would consider (from TMPDIR and the like, then the
    platform's own), not the working directory; ``socket_path`` takes the first that fits."""
    listed = list(getattr(tempfile, "_candidate_tempdir_list", lambda: [])())  # no literal paths here
    if listed and listed[-1] == os.getcwd():
        listed.pop()  # tempfile's last resort: a socket never goes in the user's working directory
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    return [Path(d) for d in dict.fromkeys(([runtime] if runtime else []) + listed)]


def fits(path: Path) -> bool:
    return len(os.fsencode(str(path))) <= SUN_PATH_MAX


def socket_path(private: Path) -> tuple[Path, Optional[Path]]:
    """The router's socket: in ``private`` (the run's own 0700 directory) if the path fits,
    else in a new short 0700 directory (returned second: the run must remove it)."""
    path = Path(private).resolve() / SOCKET_NAME
    if fits(path):
        return path, None
    for base in short_bases():
        if not fits(base / f"{PREFIX}sock-xxxxxxxx" / SOCKET_NAME):
            continue
        try:
            short = Path(tempfile.mkdtemp(prefix=f"{PREFIX}sock-", dir=base))  # mode 0700
        except OSError:
            continue
        return short / SOCKET_NAME, short
    raise RunDirError(f"no Unix socket path of at most {SUN_PATH_MAX} bytes can be made ({path} is "
                      f"{len(os.fsencode(str(path)))}; tried {', '.join(map(str, short_bases())) or 'no other place'}): "
                      "set TMPDIR or XDG_RUNTIME_DIR to a shorter directory (a run never falls back to TCP)")
