"""Matplotlib adapter (the ``plot`` extra): PNG charts of a run record.

Only this module imports matplotlib; ``available()`` says whether it can. Charts: the
tunable L per step, the output error per task (log scale) and the cost C = U_C - U_F
(log scale), each against the step number.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Mapping, Optional, Sequence


def available() -> bool:
    return importlib.util.find_spec("matplotlib") is not None


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_run(steps: Sequence[Mapping], out_dir: str | Path, title: str = "",
             edge_labels: Optional[Sequence[str]] = None, prefix: str = "") -> list[Path]:
    """Write L.png, error.png and cost.png (with ``prefix``) into ``out_dir``; return the paths."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = [s["step"] for s in steps]
    paths = []

    fig, ax = plt.subplots(figsize=(6, 4))
    L = [s["L"] for s in steps]
    labels = edge_labels or [f"L{i + 1}" for i in range(len(L[0]) if L else 0)]
    for i, label in enumerate(labels):
        ax.plot(n, [row[i] for row in L], marker=".", label=label)
    ax.set(xlabel="step", ylabel="turnbuckle length L", title=f"{title} L".strip())
    ax.legend(fontsize="small", ncol=2)
    paths.append(_save(fig, out / f"{prefix}L.png", plt))

    fig, ax = plt.subplots(figsize=(6, 4))
    tasks = list(dict.fromkeys(s["task"] for s in steps))
    for task in tasks:
        pts = [(s["step"], s["error"]) for s in steps if s["task"] == task and s["error"] and s["error"] > 0]
        if pts:
            ax.semilogy(*zip(*pts), marker=".", label=f"task {task}")
    ax.set(xlabel="step", ylabel="output error (free state)", title=f"{title} error".strip())
    ax.legend(fontsize="small")
    paths.append(_save(fig, out / f"{prefix}error.png", plt))

    fig, ax = plt.subplots(figsize=(6, 4))
    pts = [(s["step"], s["contrast"]) for s in steps if s["contrast"] is not None and s["contrast"] > 0]
    if pts:
        ax.semilogy(*zip(*pts), marker=".", color="k")
    ax.set(xlabel="step", ylabel="cost C = U_C - U_F", title=f"{title} cost".strip())
    paths.append(_save(fig, out / f"{prefix}cost.png", plt))
    return paths


def _save(fig, path: Path, plt) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
