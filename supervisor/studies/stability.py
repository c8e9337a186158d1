"""After-the-fact diagnosis of a training run: failure modes the halting rules do not name.

The halting rules stop a run (converged, diverged, updates-zero, step-limit); some of
those stops hide what went wrong. ``diagnose(run)`` reads a ``RunResult`` (or its step
records) and returns ``Finding``s, each with a kind, the steps and edges concerned and a
sentence for people (docs/STABILITY.md):

- ``quantisation-stall``: turnbuckles asked to move (dL_requested != 0) but none moved
  (every |request| below half a step) while some task's error is above the threshold:
  learning has stalled on the actuator's resolution, not converged;
- ``overshoot-cycle``: the run halted on updates-zero (or ran to its limit) with updates
  that cancel over two steps while edges hit their range ends and the error did not fall:
  the tasks (or one too large alpha) push edges across their whole range and back;
- ``cost-spikes``: a task's cost C = U_C - U_F jumped up by ``spike_factor`` or more from
  its previous step on that task (overtraining's "unlearning spikes");
- ``negative-contrast``: C < 0 at some step: the clamped state lies in a lower basin than
  the free one (a nudge crossed into another minimum), so the update is not coupled
  learning's; ``basin_crossing`` tests a single step exactly (release the clamp, relax);
- ``slack-lengthened``: a tunable edge slack in the free or clamped state of a task and
  lengthened by that task's update on ``slack_steps`` or more of its steps: the clamp
  stretches an edge that carries no force, so the rule makes it slacker (the buckled edge
  of the nonlinear network, before it shows as divergence);
- ``buckled-edge``: the run diverged with slack tunable edges among those whose updates grew.

Pure: works on records only, except ``basin_crossing`` which relaxes once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional

import numpy as np

KINDS = ("quantisation-stall", "overshoot-cycle", "cost-spikes", "negative-contrast", "slack-lengthened",
         "buckled-edge")


@dataclass(frozen=True)
class Finding:
    kind: str
    message: str
    steps: tuple[int, ...] = ()
    edges: tuple[int, ...] = field(default_factory=tuple)

    def as_dict(self) -> dict:
        return {"kind": self.kind, "message": self.message, "steps": list(self.steps), "edges": list(self.edges)}


def _get(record: Any, name: str):
    return record[name] if isinstance(record, Mapping) else getattr(record, name)


def diagnose(run: Any, error_threshold: Optional[float] = None, spike_factor: float = 10.0,
             slack_steps: int = 3) -> list[Finding]:
    """Findings for a ``RunResult`` (its steps, halt, tunable edges and config)."""
    steps = list(run.steps)
    if error_threshold is None:
        error_threshold = getattr(run.config, "error_threshold", None)
    halted = run.halted
    tunable = [int(e) for e in run.tunable]
    findings: list[Finding] = []
    for check in (_quantisation_stall, _overshoot_cycle):
        f = check(steps, halted, tunable, error_threshold)
        if f is not None:
            findings.append(f)
    findings += _cost_spikes(steps, spike_factor)
    findings += _negative_contrast(steps)
    findings += _slack_lengthened(steps, tunable, slack_steps)
    f = _buckled(run, steps)
    if f is not None:
        findings.append(f)
    return findings


def _unlearned(steps, threshold) -> bool:
    if not steps:
        return False
    errors = _get(steps[-1], "errors")
    if threshold is None:
        return True
    return any(e is None or not e < threshold for e in errors.values())


def _learned(steps, factor: float = 2.0) -> bool:
    """The run's last task error is ``factor`` below that task's first: whatever the updates
    do at the end, the run did learn (a slow, noisy descent is not an overshoot cycle)."""
    task = _get(steps[-1], "task")
    first = next(_get(s, "error") for s in steps if _get(s, "task") == task)
    last = _get(steps[-1], "error")
    return bool(np.isfinite(first) and np.isfinite(last) and last * factor < first)


def _quantisation_stall(steps, halted, tunable, threshold) -> Optional[Finding]:
    if not steps or not _unlearned(steps, threshold):
        return None
    last = steps[-2:] if len(steps) >= 2 else steps[-1:]
    requested = np.array([_get(s, "dL_requested") for s in last], dtype=float)
    done = np.array([_get(s, "dL_done") for s in last], dtype=float)
    if np.all(done == 0.0) and np.any(requested != 0.0):
        biggest = float(np.max(np.abs(requested)))
        return Finding("quantisation-stall",
                       f"learning stalled: edges asked for updates up to {biggest:.3g} but no turnbuckle "
                       f"moved (each request below half a step) while the error is above the threshold",
                       tuple(int(_get(s, "step")) for s in last), tuple(tunable))
    return None


def _overshoot_cycle(steps, halted, tunable, threshold, window: int = 6) -> Optional[Finding]:
    if halted not in ("updates-zero", "step-limit") or len(steps) < window or not _unlearned(steps, threshold):
        return None
    tail = steps[-window:]
    done = np.array([_get(s, "dL_done") for s in tail], dtype=float)
    saturated = sorted({int(e) for s in tail for e in _get(s, "saturated")})
    if not saturated or not np.any(np.abs(done) > 0):
        return None
    moving = np.abs(done).mean(axis=0)
    net = np.abs(done.sum(axis=0))
    cancels = net <= 0.25 * np.abs(done).sum(axis=0)
    errors = [_get(s, "error") for s in tail]
    if not (np.any(cancels & (moving > 0)) and errors[-1] >= 0.9 * min(errors)) or _learned(steps):
        return None
    edges = tuple(tunable[i] for i in np.flatnonzero(cancels & (moving > 0)))
    return Finding("overshoot-cycle",
                   f"halted '{halted}' without learning: over the last {window} steps the updates of "
                   f"edge(s) {list(edges)} cancel while edge(s) {saturated} hit their range ends and the "
                   f"error stays at {errors[-1]:.3g} (measured before step {_get(tail[-1], 'step')}'s update; alpha "
                   "too large, or the tasks fight)",
                   tuple(int(_get(s, "step")) for s in tail), edges)


def _cost_spikes(steps, factor: float) -> list[Finding]:
    previous: dict[str, float] = {}
    spikes = []
    for s in steps:
        task, c = _get(s, "task"), _get(s, "contrast")
        p = previous.get(task)
        if p is not None and c is not None and p > 0 and c >= factor * p:
            spikes.append((int(_get(s, "step")), c / p))
        if c is not None:
            previous[task] = c
    if not spikes:
        return []
    worst = max(r for _, r in spikes)
    return [Finding("cost-spikes", f"{len(spikes)} step(s) where a task's cost jumped up {factor:g}x or more "
                                   f"(worst {worst:.3g}x): overtraining's unlearning spikes",
                    tuple(st for st, _ in spikes))]


def _negative_contrast(steps) -> list[Finding]:
    bad = [int(_get(s, "step")) for s in steps if _get(s, "contrast") is not None and _get(s, "contrast") < 0]
    if not bad:
        return []
    return [Finding("negative-contrast", f"contrast C = U_C - U_F < 0 at {len(bad)} step(s): the clamped state "
                                         "fell into a lower energy basin than the free state", tuple(bad))]


def _slack_lengthened(steps, tunable, need: int) -> list[Finding]:
    index = {e: i for i, e in enumerate(tunable)}
    hits: dict[tuple[str, int], list[int]] = {}
    for s in steps:
        done = _get(s, "dL_done")
        for e in _get(s, "slack"):
            e = int(e)
            if e in index and done[index[e]] > 0:
                hits.setdefault((_get(s, "task"), e), []).append(int(_get(s, "step")))
    out = []
    for (task, e), at in sorted(hits.items(), key=lambda kv: kv[0][1]):
        if len(at) >= need:
            out.append(Finding("slack-lengthened",
                               f"edge {e} is slack in task {task!r} and that task lengthened it on {len(at)} "
                               f"step(s): the clamp stretches an edge that carries no force (buckled edge)",
                               tuple(at), (e,)))
    return out


def _buckled(run, steps) -> Optional[Finding]:
    halt = getattr(run, "halt", None)
    if halt is None or halt.reason != "diverged" or not steps:
        return None
    slack = {int(e) for s in steps[-4:] for e in _get(s, "slack")}
    grown = {int(e) for e in halt.edges}
    both = sorted(slack & grown)
    if not both:
        return None
    return Finding("buckled-edge", f"edge(s) {both} went slack (buckled) and their updates grew: the rule "
                                   "keeps lengthening an edge that carries no force", (int(halt.step),), tuple(both))


def basin_crossing(physics, task, free, clamped, rel: float = 1e-6) -> tuple[bool, float]:
    """Did the clamped state leave the free state's basin? Release the clamp (outputs free
    again), relax from the clamped positions, and compare with the free state. Returns
    (crossed, largest per-node distance of the released state from the free state)."""
    from physics_server.solvers import relax
    net = physics.net
    hold = physics.scene.free_hold(task)
    r = relax(net, hold, x0=clamped.x, method=physics.solver, ftol=physics.ftol, certify=False,
              **{k: v for k, v in physics.solver_options.items() if k != "certify"})
    d = r.x - free.x
    dist = float(np.sqrt(np.max(np.einsum("ij,ij->i", d, d)))) if d.size else 0.0
    scale = float(np.median(np.linalg.norm(net.positions[net.edges[:, 1]] - net.positions[net.edges[:, 0]], axis=1)))
    return dist > rel * max(scale, 1e-300) or not math.isfinite(dist), dist


def two_well_scene():
    """The smallest scene with two energy basins, for the basin-crossing case: a node on two
    compressed springs between (-1, 0) and (1, 0) (rest length 1.5), minima at
    y = +-sqrt(1.25); the output is its y, the target lies in the other basin (y = -1)."""
    from physics_server.network import make_network
    from physics_server.scenes import Scene, Task
    x = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.6]])
    fixed = np.array([[True, True], [True, True], [False, False]])
    net = make_network(x, [[0, 2], [1, 2]], k=1.0, L=1.5, L_min=1.0, L_max=2.0, fixed=fixed)
    task = Task("snap", inputs=[], outputs=[(2, 1, -1.0)])
    return Scene(name="bistable", description="two-well toy", network=net, units={"length": "1"},
                 task_sets={"snap": [task]}, default_task_set="snap", tunable=[0, 1],
                 defaults={"ftol": 1e-11}, initial={"method": "fixed"})
