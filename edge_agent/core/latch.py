"""The latched halt: a component that heard its run's ``halt`` keeps it in a file of its own,
so that it (restarted, or started late) refuses to be driven until the operator resumes the
run (``unhalt``, PROTOCOL.md section 4). Stdlib only; pure but for the file.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

EXIT_HALTED = 4  # every component's exit status when it started into a halted run and was not resumed
LATCH_NAME = "halted"  # in <state dir>/<run>/: one file per run and state directory, whoever heard the halt


def latch_file(state_dir: Path, run: str) -> Path:
    """Where the components that keep their state in ``state_dir`` keep ``run``'s halt."""
    from edge_agent.protocol.keys import check_id
    return Path(state_dir) / check_id(run, "run") / LATCH_NAME


@dataclass(frozen=True)
class Latched:
    """A run's halt as kept: ``reason``, ``by`` (who sent it; "" unsaid), ``step``."""

    reason: str
    by: str
    step: int

    def text(self) -> str:
        """``halted: <reason> (by <who>, step N)``, the line every refusal says."""
        return f"halted: {self.reason} (by {self.by or 'an unnamed sender'}, step {self.step})"


def save(path: Path, latched: Latched) -> None:
    """Written whole or not at all (a rename): a crash leaves the old file or the new one. The
    components of one state directory all write it at the same halt: each through a file of
    its own (pid), so no writer renames another's half-written one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"reason": latched.reason, "by": latched.by, "step": latched.step}), encoding="utf-8")
    os.replace(tmp, path)


def keep(path: Path, latched: Latched, log) -> None:
    """``save``, a failure logged: a halt heard must end the component even if its disk is full."""
    try:
        save(path, latched)
    except OSError as exc:
        log.error("the halt could not be kept in %s (%s): restarted, this component will not know of it", path, exc)


def load(path: Path) -> Optional[Latched]:
    """The halt kept in ``path``, or None. A file that does not read as one is a halt too
    (unknown reason): a component that cannot tell must not drive."""
    try:
        raw = Path(path).read_bytes()
    except FileNotFoundError:
        return None
    try:
        data = json.loads(raw.decode("utf-8"))  # (bytes that are not UTF-8: a ValueError, so a halt too)
        return Latched(str(data["reason"]), str(data.get("by", "")), int(data["step"]))
    except (ValueError, KeyError, TypeError):
        return Latched(f"unreadable halt file {Path(path).name}", "", 0)


def clear(path: Path) -> None:
    Path(path).unlink(missing_ok=True)
