"""What `clnet.train` and `clnet.relax` return: the CLI's summary and record, as attributes."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional


@dataclass(frozen=True)
class TrainResult:
    """One training run, read back from its record (the rows and summary the CLI writes).

    Errors are per task, each measured at a stated moment: ``error_initial`` before the
    first update, ``error_last_step`` in the last step's free state (before its update: what
    the halting rules saw), ``error_final`` after the last update (noise-free)."""

    scene: str
    halted: str                   # converged, updates-zero, step-limit, diverged, unlearnable, failed, interrupted
    halt_message: str
    reached_threshold: Optional[bool]  # every final error below error_threshold (None: no threshold)
    error_threshold: Optional[float]
    tunable: list                 # the tunable edges' indices (agents' ids are str(index))
    L_initial: list
    L_final: list
    error_initial: dict
    error_last_step: dict
    error_final: dict
    cost_initial: float
    cost_final: float
    steps: list = field(repr=False)       # one dict a step, as steps.jsonl holds it
    summary: dict = field(repr=False)     # summary.json, whole
    record: Optional[Path] = None         # where the record is (None: no_record=True)
    exit_status: int = 0                  # the CLI's exit status for this run
    report: str = field(default="", repr=False)  # what `clnet train` prints for people
    k_initial: Optional[list] = None      # where edges learn k
    k_final: Optional[list] = None

    @classmethod
    def from_summary(cls, summary: dict, steps: list, record: Optional[Path], exit_status: int,
                     report: str) -> "TrainResult":
        return cls(scene=summary["scene"], halted=summary["halted"], halt_message=summary.get("halt_message") or "",
                   reached_threshold=summary.get("reached_threshold"), error_threshold=summary.get("error_threshold"),
                   tunable=summary.get("tunable", []), L_initial=summary.get("L_initial", []),
                   L_final=summary.get("L_final", summary.get("L", [])), error_initial=summary.get("error_initial", {}),
                   error_last_step=summary.get("error_last_step", {}), error_final=summary.get("error_final", {}),
                   cost_initial=summary.get("cost_initial", float("nan")),
                   cost_final=summary.get("cost_final", float("nan")), steps=steps, summary=summary,
                   record=record, exit_status=exit_status, report=report,
                   k_initial=summary.get("k_initial"), k_final=summary.get("k_final"))


@dataclass(frozen=True)
class RelaxResult:
    """One relaxed state: the fields of `clnet relax --json` (``data`` has them all)."""

    scene: str
    task: str
    state: str
    success: bool
    message: str
    fmax: float
    energy: float
    nit: int
    solver: str
    outputs: list
    targets: list
    edge_lengths: list = field(repr=False)
    data: dict = field(repr=False)

    @classmethod
    def from_report(cls, report: dict) -> "RelaxResult":
        return cls(**{name: report[name] for name in ("scene", "task", "state", "success", "message", "fmax",
                                                      "energy", "nit", "solver", "outputs", "targets",
                                                      "edge_lengths")}, data=report)
