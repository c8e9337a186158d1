"""Watching the supervisor's liveliness token: a component that loses its supervisor keeps
its state and waits; it gives up only after a grace period the user sets.

The rule (``GraceRule``) is pure: it is told when the token came and went and when it is
asked, and answers how long is left. ``SupervisorWatch`` is its Zenoh shell: a liveliness
subscriber on ``clnet/<run>/alive/supervisor`` and one timer. A cut-off component (its
network gone) sees the same thing as a crashed supervisor: the token disappears.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable, Optional

log = logging.getLogger("clnet.liveness")

DEFAULT_GRACE_S = 300.0


def grace_seconds(text: str) -> float:
    """argparse type of ``--grace``: seconds > 0."""
    import argparse
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0 seconds, got {text}")
    return value


class GraceRule:
    """When a component gives up: ``grace_s`` after its supervisor was last seen going away
    (never before the supervisor has been seen at all: components start before it)."""

    def __init__(self, grace_s: float) -> None:
        if not grace_s > 0:
            raise ValueError(f"grace must be > 0 seconds, got {grace_s}")
        self.grace_s = float(grace_s)
        self.seen = False
        self.lost_at: Optional[float] = None

    def up(self, now: float) -> None:
        self.seen, self.lost_at = True, None

    def down(self, now: float) -> None:
        if self.lost_at is None:
            self.lost_at = now

    def left(self, now: float) -> Optional[float]:
        """Seconds until giving up (<= 0: give up now), or None while there is nothing to wait out."""
        if self.lost_at is None:
            return None
        return self.grace_s - (now - self.lost_at)


class SupervisorWatch:
    """Calls ``on_give_up(message)`` once, ``grace_s`` after the run's supervisor went away
    and did not come back."""

    def __init__(self, session, run: str, grace_s: float, on_give_up: Callable[[str], None],
                 who: str = "component", clock: Callable[[], float] = time.monotonic) -> None:
        import zenoh

        from edge_agent import protocol as p
        self.run, self.who, self._clock = run, who, clock
        self.rule = GraceRule(grace_s)
        self._on_give_up = on_give_up
        self._lock = threading.Lock()
        self._timer: Optional[threading.Timer] = None
        self.gave_up: Optional[str] = None
        self._sub = session.liveliness().declare_subscriber(
            p.supervisor_token(run), zenoh.handlers.Callback(self._on_token, indirect=False), history=True)

    def _on_token(self, sample) -> None:
        import zenoh
        now = self._clock()
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if self.rule.lost_at is not None:
                    log.warning("%s: the supervisor of run %s is back after %.1f s", self.who, self.run,
                                now - self.rule.lost_at)
                self.rule.up(now)
                self._cancel()
                return
            self.rule.down(now)
            log.warning("%s: the supervisor of run %s is gone (crashed, or this host is cut off): keeping "
                        "the state and waiting up to %g s for it", self.who, self.run, self.rule.grace_s)
            self._cancel()
            self._timer = threading.Timer(max(0.0, self.rule.left(now) or 0.0), self._expire)
            self._timer.daemon = True
            self._timer.start()

    def _expire(self) -> None:
        with self._lock:
            left = self.rule.left(self._clock())
            if left is None or left > 0 or self.gave_up is not None:
                return
            self.gave_up = (f"{self.who}: no supervisor of run {self.run} for {self.rule.grace_s:g} s "
                            "(crashed, or this host is cut off): giving up; the state is saved, and a restart "
                            "resumes from it")
        log.error("%s", self.gave_up)
        self._on_give_up(self.gave_up)

    def _cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    def close(self) -> None:
        with self._lock:
            self._cancel()
        self._sub.undeclare()
