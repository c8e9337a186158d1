"""A process of a run dies with the process that started it (issue 22 item 4).

A launcher that is SIGKILLed cannot stop its children, and each child leads its own
session, so nothing else would. Two layers, both cheap:

- Linux: ``die_with_parent`` runs in the child between fork and exec (``preexec_fn``) and
  asks the kernel for SIGTERM when the parent goes (``prctl(PR_SET_PDEATHSIG)``): the child
  ends as if its launcher had stopped it, by its own SIGTERM handler.
- Everywhere: ``watch_parent`` (called by each entry point) reads the parent's pid from
  ``CLNET_PARENT_PID`` and waits for that process to end (a pidfd on Linux, else a poll of
  ``getppid``); then it sends the SIGTERM itself where the kernel did not, and after
  ``grace_s`` ends the process outright: a wrap-up that hangs on a dead bus cannot keep it.

Standard library only: it runs on a small board.
"""
from __future__ import annotations

import ctypes
import os
import select
import signal
import sys
import threading
import time
from typing import Optional

PARENT_ENV = "CLNET_PARENT_PID"
GRACE_S = 3.0
POLL_S = 0.25  # where no pidfd is to be had
_PR_SET_PDEATHSIG, _PR_GET_PDEATHSIG = 1, 2


def _load_prctl():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


# looked up once, at import: a preexec_fn must not dlopen (another thread may hold its lock)
_PRCTL = _load_prctl()


def die_with_parent(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel to send ``sig`` when the parent exits (Linux); True if it will.
    Safe in a ``preexec_fn``: one system call through a function looked up beforehand."""
    return _PRCTL is not None and _PRCTL(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0


def parent_death_signal() -> int:
    """The signal the kernel will send this process when its parent exits (0: none)."""
    if _PRCTL is None:
        return 0
    out = ctypes.c_int(0)
    return out.value if _PRCTL(_PR_GET_PDEATHSIG, ctypes.byref(out), 0, 0, 0) == 0 else 0


def expected_parent() -> Optional[int]:
    """The pid a launcher put in CLNET_PARENT_PID (None: started by hand, no watch)."""
    text = os.environ.get(PARENT_ENV, "")
    return int(text) if text.isdigit() and int(text) > 1 else None


def wait_for_exit(pid: int, still_parent: bool = False) -> None:
    """Block until process ``pid`` has ended. ``still_parent``: it is this process's parent,
    so a changed ``getppid`` also means it ended (and a recycled pid cannot fool us)."""
    if still_parent and os.getppid() != pid:
        return
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return
    except (AttributeError, OSError):
        fd = None
    if fd is not None:
        try:
            select.select([fd], [], [])
        finally:
            os.close(fd)
        return
    while (os.getppid() == pid) if still_parent else alive(pid):
        time.sleep(POLL_S)


def alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _end_when_orphaned(parent: int, grace_s: float) -> None:
    wait_for_exit(parent, still_parent=True)
    if parent_death_signal() == 0:
        os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(grace_s)
    os._exit(128 + signal.SIGTERM)  # the wrap-up took too long: the run is over regardless


def watch_parent(grace_s: float = GRACE_S) -> Optional[threading.Thread]:
    """Start the watch if a launcher asked for it (CLNET_PARENT_PID); the thread, or None."""
    parent = expected_parent()
    if parent is None:
        return None
    thread = threading.Thread(target=_end_when_orphaned, args=(parent, grace_s), daemon=True,
                              name="clnet-lifeline")
    thread.start()
    return thread
