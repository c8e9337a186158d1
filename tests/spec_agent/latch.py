"""The latched halt of PROTOCOL.md section 4 (schema 7): a halt heard is kept in the state
directory, so an agent started into a halted run drives nothing."""
from __future__ import annotations

import json
import os
from typing import Optional


def path(state_dir: str, run: str) -> str:
    return os.path.join(state_dir, run, "halted")


def keep(state_dir: str, halt: dict) -> None:
    """Write the halt whole or not at all: a file of our own renamed over the old."""
    target = path(state_dir, halt["run"])
    os.makedirs(os.path.dirname(target), exist_ok=True)
    fresh = f"{target}.{os.getpid()}.new"  # the agents of a run may share one state directory
    with open(fresh, "w", encoding="utf-8") as f:
        json.dump({"reason": halt["reason"], "by": halt.get("by") or "", "step": halt["step"]}, f)
    os.replace(fresh, target)


def kept(state_dir: str, run: str) -> Optional[dict]:
    """The halt kept for `run` (reason, by, step), or None; a file that does not read as a halt
    is one."""
    try:
        with open(path(state_dir, run), "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        return None
    try:
        data = json.loads(raw.decode("utf-8"))
        halt = {"reason": data["reason"], "by": data.get("by"), "step": data["step"]}
        if isinstance(halt["reason"], str) and isinstance(halt["step"], int) and \
                (halt["by"] is None or isinstance(halt["by"], str)):
            return halt
    except (ValueError, KeyError, TypeError, AttributeError):
        pass
    return {"reason": "the kept halt file does not read as a halt", "by": None, "step": 0}


def clear(state_dir: str, run: str) -> None:
    try:
        os.remove(path(state_dir, run))
    except FileNotFoundError:
        pass


def line(halt: dict) -> str:
    """What a component says when it starts into a halted run."""
    return f"halted: {halt['reason']} (by {halt.get('by') or 'an unnamed sender'}, step {halt['step']})"
