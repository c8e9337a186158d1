"""Halting rules of a training run, checked after every step; the first that fires wins.

- ``converged``:    every task's latest output error is below ``error_threshold``;
- ``diverged``:     a non-finite error or update; or, while a task's error does not fall
                    over consecutive steps of that task:
                    * a slack edge keeps being lengthened by updates that do not converge
                      (over ``slack_window`` steps each update is positive and the last is
                      at least ``slack_shrink`` of the first; growing is the paper's case):
                      the buckled edge carries no force, yet the rule keeps lengthening it,
                      decoupling it further (a slack edge being shortened is recovering);
                    * any edge's update grows over ``divergence_window`` steps (long enough
                      not to stop the transient oscillations of a large alpha that still
                      converges: on the one-output symmetry task alpha = 2 grows its
                      updates for up to 8 steps of a task, and alpha = 2.3 has unlearning
                      spikes of 10-20, before they settle);
- ``updates-zero``: the realised updates averaged over the last two steps are zero within
                    ``zero_update_tol`` on every edge (the paper's rule: with alternating
                    tasks the two updates can cancel; with a turnbuckle, no half-turn left);
- ``unlearnable``:  over ``stuck_window`` steps of a task its error has not moved (to a
                    relative 1e-9) while every edge got the same non-zero update each step:
                    the error does not depend on what is learned, so the updates never end
                    (a relative-motion task learned with rest lengths: paper, Appendix F);
                    a slack edge taking up its slack is not this (it carries no force yet);
- ``step-limit``:   ``max_steps`` steps observed (counted here: a run resumed or a later
                    trial may number its steps from anywhere).

Pure: the caller feeds observations, nothing is read from a clock or a file.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Hashable, Mapping, Optional, Sequence

import numpy as np

REASONS = ("converged", "diverged", "updates-zero", "unlearnable", "step-limit")
STUCK_REL = 1e-9  # "has not moved": errors and updates equal to this relative tolerance


@dataclass(frozen=True)
class HaltingRules:
    """Thresholds; ``None`` switches a rule off (the step limit should always be set)."""

    error_threshold: Optional[float] = None
    max_steps: Optional[int] = None
    zero_update_tol: Optional[float] = None
    divergence_window: int = 25
    slack_window: int = 4
    slack_shrink: float = 0.5
    divergence_fall: float = 0.05  # the error must fall by at least this fraction, or it "does not fall"
    stuck_window: int = 5

    def __post_init__(self) -> None:
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        for name in ("divergence_window", "slack_window", "stuck_window"):
            if getattr(self, name) < 2:
                raise ValueError(f"{name} must be >= 2, got {getattr(self, name)}")
        if not 0.0 <= self.slack_shrink:
            raise ValueError(f"slack_shrink must be >= 0, got {self.slack_shrink}")
        for name in ("error_threshold", "zero_update_tol"):
            value = getattr(self, name)
            if value is not None and not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")


@dataclass(frozen=True)
class HaltDecision:
    """Why a run stopped: ``reason`` is one of REASONS, ``message`` says it for people."""

    reason: str
    message: str
    step: int
    edges: tuple[Hashable, ...] = ()

    def as_dict(self) -> dict:
        return {"reason": self.reason, "message": self.message, "step": self.step,
                "edges": list(self.edges)}


@dataclass
class _TaskHistory:
    errors: list[float] = field(default_factory=list)
    updates: list[np.ndarray] = field(default_factory=list)


class Halting:
    """Accumulates per-step observations and applies ``HaltingRules``."""

    def __init__(self, rules: HaltingRules, edges: Sequence[Hashable], tasks: Sequence[str]):
        self.rules = rules
        self.edges = tuple(edges)
        self.tasks = tuple(tasks)
        self._saturated: tuple = ()
        self._updates: list[np.ndarray] = []   # one per observed step (steps may not start at 1)
        self._by_task: dict[str, _TaskHistory] = {}

    def observe(self, step: int, task: str, errors: Mapping[str, float], update: Sequence[float],
                slack: Sequence[Hashable] = (), saturated: Sequence[Hashable] = ()) -> Optional[HaltDecision]:
        """Record step ``step`` (task trained, latest error of every task, realised dL per
        edge in roster order, slack edges, edges stopped at a range end) and return a
        decision, or None to go on."""
        self._saturated = tuple(saturated)
        u = np.asarray(update, dtype=float).reshape(-1)
        if u.shape != (len(self.edges),):
            raise ValueError(f"update: expected {len(self.edges)} values, got {u.shape[0]}")
        if task not in self.tasks:
            raise ValueError(f"task {task!r} is not one of {list(self.tasks)}")
        history = self._by_task.setdefault(task, _TaskHistory())
        history.errors.append(float(errors[task]))
        history.updates.append(u)
        self._updates.append(u)
        for check in (self._nonfinite, self._converged, self._diverged, self._zero, self._stuck, self._limit):
            decision = check(step, task, errors, u, tuple(slack))
            if decision is not None:
                return decision
        return None

    # --- the rules -------------------------------------------------------------------------
    def _nonfinite(self, step, task, errors, u, slack) -> Optional[HaltDecision]:
        bad = [name for name, e in errors.items() if not math.isfinite(e)]
        if bad or not np.all(np.isfinite(u)):
            what = f"error of task(s) {bad}" if bad else "update"
            return HaltDecision("diverged", f"non-finite {what} at step {step}", step)
        return None

    def _converged(self, step, task, errors, u, slack) -> Optional[HaltDecision]:
        threshold = self.rules.error_threshold
        if threshold is None or any(t not in errors for t in self.tasks):
            return None  # a task not measured yet cannot count as learned
        if all(errors[t] < threshold for t in self.tasks):
            shown = ", ".join(f"{name} {e:.3g}" for name, e in errors.items())
            return HaltDecision("converged", f"every task's error is below {threshold:g} ({shown}; each measured "
                                             f"in its latest free state, step {step}'s before its update)", step)
        return None

    def _diverged(self, step, task, errors, u, slack) -> Optional[HaltDecision]:
        history = self._by_task[task]
        floor = self.rules.zero_update_tol or 0.0
        for w, only_slack in ((self.rules.slack_window, True), (self.rules.divergence_window, False)):
            if len(history.updates) < w:
                continue
            errs = history.errors[-w:]
            if errs[-1] <= (1.0 - self.rules.divergence_fall) * errs[0]:
                continue  # the error is falling: this is learning, however the updates look
            window = np.array(history.updates[-w:])           # (w, edges)
            mags = np.abs(window)
            if only_slack:
                persistent = np.all(window > floor, axis=0) & (mags[-1] >= self.rules.slack_shrink * mags[0])
                named = set(slack)   # (a set: `in` a tuple of every slack edge was O(E x slack) a step)
                flagged = persistent & np.fromiter((e in named for e in self.edges), dtype=bool, count=len(self.edges))
            else:
                flagged = np.all(np.diff(mags, axis=0) > 0, axis=0) & (mags[-1] > floor)
            if np.any(flagged):
                return self._divergence(step, task, w, mags, flagged, errs, slack, only_slack)
        return None

    def _divergence(self, step, task, w, mags, flagged, errs, slack, only_slack) -> HaltDecision:
        edges = tuple(self.edges[i] for i in np.flatnonzero(flagged))
        if only_slack:
            what = f"slack edge(s) {list(edges)} kept being lengthened by updates that do not converge"
        else:
            what = f"updates of edge(s) {list(edges)} grew"
        slack_named = [e for e in edges if e in slack]
        note = f"; slack: {slack_named}" if slack_named else ""
        return HaltDecision(
            "diverged",
            f"{what} over {w} steps of task {task!r} ({mags[0, flagged].max():.3g} -> "
            f"{mags[-1, flagged].max():.3g}) while its error did not fall "
            f"({errs[0]:.3g} -> {errs[-1]:.3g}){note}", step, edges)

    def _zero(self, step, task, errors, u, slack) -> Optional[HaltDecision]:
        tol = self.rules.zero_update_tol
        if tol is None or len(self._updates) < 2:
            return None
        mean = 0.5 * (self._updates[-1] + self._updates[-2])
        if float(np.max(np.abs(mean), initial=0.0)) > tol:
            return None
        text = f"updates averaged to zero over steps {step - 1}-{step} (within {tol:g} on every edge)"
        threshold = self.rules.error_threshold
        high = {t: e for t, e in errors.items() if threshold is not None and e >= threshold}
        if high:
            shown = ", ".join(f"{t} {e:.3g}" for t, e in high.items())
            text += f"; learning stalled with error above {threshold:g} ({shown}, measured before step {step}'s update)"
            if self._saturated:
                text += f"; edge(s) {list(self._saturated)} stopped at a range end"
        return HaltDecision("updates-zero", text, step, tuple(self._saturated))

    def _stuck(self, step, task, errors, u, slack) -> Optional[HaltDecision]:
        history, w = self._by_task[task], self.rules.stuck_window
        if len(history.updates) < w:
            return None
        errs = np.array(history.errors[-w:])
        window = np.array(history.updates[-w:])
        scale = float(np.max(np.abs(window), initial=0.0))
        if scale == 0.0 or np.ptp(errs) > STUCK_REL * max(float(np.max(np.abs(errs))), 1e-300):
            return None
        if float(np.max(np.ptp(window, axis=0))) > STUCK_REL * scale:
            return None
        is_slack = np.array([e in slack for e in self.edges], dtype=bool)
        if not np.any((window[-1] != 0) & ~is_slack):
            return None  # only slack edges move: they carry no force, so the error waits for them
        return HaltDecision(
            "unlearnable",
            f"task {task!r}: error {errs[-1]:.6g} unchanged over {w} steps while every edge got the same "
            f"non-zero update each step (up to {scale:.3g}): its error does not depend on what is learned "
            "(e.g. a relative-motion task learned with rest lengths; learn stiffness instead: --learn k)", step)

    def _limit(self, step, task, errors, u, slack) -> Optional[HaltDecision]:
        if self.rules.max_steps is not None and len(self._updates) >= self.rules.max_steps:
            return HaltDecision("step-limit", f"step limit of {self.rules.max_steps} reached", step)
        return None
