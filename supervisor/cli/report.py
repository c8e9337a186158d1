"""The end-of-run report for people, from the summary: how the run ended in words, every
error figure with the moment it was measured and its unit, whether the threshold was
reached (and if not, where and why it stalled), what was learned, where the record and its
charts are. Pure: the lines are returned, cmd_train prints them."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

BEFORE_FIRST = "before the first update"
AFTER_LAST = "after the last update"


def length_unit(scene) -> str:
    """" cm" for a scene in cm; "" for simulation units (a unit written "1")."""
    units = getattr(scene, "units", None)
    length = units.get("length") if isinstance(units, dict) else None
    return f" {length}" if isinstance(length, str) and length.isalpha() else ""


def energy_unit(scene) -> str:
    """"N cm" for a scene in N and cm; "" in simulation units."""
    units = getattr(scene, "units", None) or {}
    force = units.get("force") if isinstance(units, dict) else None
    length = length_unit(scene).strip()
    return f"{force} {length}" if length and isinstance(force, str) and force.isalpha() else ""


def reached_threshold(summary: dict) -> Optional[bool]:
    """Every task's final error (after the last update) below the error threshold; None
    without a threshold or without final errors."""
    threshold, final = summary.get("error_threshold"), summary.get("error_final") or {}
    if threshold is None or not final:
        return None
    return all(e is not None and e < threshold for e in final.values())


def halted_words(run: dict, unit: str) -> str:
    """``halted: REASON (what happened)``, the step limit said as what it is."""
    halted, message = run["halted"], run.get("halt_message") or ""
    if halted == "step-limit":
        return (f"halted: step-limit (ran the {run.get('max_steps', run['steps'])} steps it was given, --steps; "
                "no other halting rule fired first)")
    return f"halted: {halted} ({message})"


def error_words(run: dict, unit: str) -> str:
    """Each task's error at the start and at the end, each said when."""
    parts = []
    for task, final in run["error_final"].items():
        start = run["error_initial"].get(task, float("nan"))
        parts.append(f"{task} {start:.3g}{unit} {BEFORE_FIRST} -> {final:.3g}{unit} {AFTER_LAST}")
    return "; ".join(parts)


def shortfall(run: dict, unit: str, quantum: float) -> Optional[str]:
    """"did not reach the threshold T: stalled at E, the turnbuckles' quantum" for a run
    that stopped (updates-zero, step-limit) with a final error at or above its threshold;
    None otherwise (converged, no threshold, or a failure the halt message names)."""
    threshold = run.get("error_threshold")
    if threshold is None or run["halted"] not in ("updates-zero", "step-limit") or reached_threshold(run) is not False:
        return None
    worst = max(e for e in run["error_final"].values() if e is not None)
    kinds = {f["kind"] for f in run.get("findings", ())}
    if run["halted"] == "step-limit":
        return f"did not reach the threshold {threshold:g}{unit}: at {worst:.3g}{unit} {AFTER_LAST}, when the step " \
               "limit came (more --steps, or a larger --alpha)"
    if "quantisation-stall" in kinds:
        cause = (f"the turnbuckles' quantum ({quantum:g}{unit} a step: an update alpha (s_C - s_F) under half of "
                 f"it turns nothing; a larger --alpha, or --no-quantize)")
    elif "overshoot-cycle" in kinds:
        cause = "updates that cancel over two steps (see the finding)"
    elif quantum > 0:
        cause = (f"the updates averaged to zero over two steps (the tasks' updates cancel to within half a "
                 f"turnbuckle step, {quantum:g}{unit})")
    else:
        cause = "the updates averaged to zero over two steps (the tasks' updates cancel)"
    return f"did not reach the threshold {threshold:g}{unit}: stalled at {worst:.3g}{unit}, {cause}"


def run_lines(summary: dict, unit: str) -> list[str]:
    """The lines of each run (a trial each for --trials)."""
    lines = []
    noisy = bool(summary.get("noise"))
    for run in summary.get("trials") or [summary]:
        alpha = f" alpha {run['alpha']:g}," if "trials" in summary else ""
        seen = "as measured: " if noisy and run["halted"] in ("converged", "diverged") else ""
        words = halted_words(run, unit)
        if seen:
            words = words.replace("(", f"({seen}", 1)
        lines.append(f"{summary['scene']}:{alpha} {run['steps']} steps, {words}")
        true = "true error (no sensor noise)" if noisy else "error"
        lines.append(f"  {true} {error_words(run, unit)}; cost {run['cost_initial']:.3g} -> {run['cost_final']:.3g}")
        short = shortfall(run, unit, float(run.get("quantum") or 0.0))
        if short:
            lines.append(f"  {short}")
        for finding in run.get("findings", ()):
            lines.append(f"  finding: {finding['kind']}: {finding['message']}")
    return lines


def learned_lines(summary: dict, learned: Sequence[str]) -> list[str]:
    """``learned:`` only where the run reached its threshold (or has none); else what the
    goal stands at, not called learned."""
    runs = summary.get("trials") or [summary]
    short = any(r.get("error_threshold") is not None and reached_threshold(r) is False for r in runs)
    if summary["halted"] in ("failed", "stopped", "interrupted", "diverged", "unlearnable") or short:
        return [f"  not learned; where it stands: {line}" for line in learned]
    return [f"  learned: {line}" for line in learned]


def record_line(record_dir: Optional[Path], halted: str, charts: Sequence[str], chart_note: Optional[str]) -> list[str]:
    """Where the record is and which chart to open (or why there is none)."""
    if record_dir is None:
        return []
    kept = "kept " if halted == "interrupted" else ""
    line = f"  record {kept}in {record_dir}: summary.json, steps.jsonl"
    if charts:
        line += f"; open {record_dir / charts[0]}" + (f" (also {', '.join(charts[1:])})" if charts[1:] else "")
    if chart_note:
        line += f"; {chart_note}"
    return [line]
