"""Matplotlib adapter for the benchmark charts (the ``plot`` extra), beside ``plots.py``.

Charts are written as PNG and SVG: time against accuracy with the Pareto front
(``pareto``), a log-log scaling chart with fitted exponents (``scaling``), and a generic
several-series chart (``series``) for the stability and model-choice figures.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Optional, Sequence

from supervisor.studies.plots import _pyplot, available  # noqa: F401  (one matplotlib set-up for the package)

_MARKERS = "os^vD<>PXh*"
_TINY = 1e-17   # exact results (error 0) are drawn at this floor of the log axis


def _save(fig, stem: Path, plt) -> list[Path]:
    from matplotlib.ticker import NullFormatter
    for ax in fig.axes:   # log axes: label the decades only, so tick labels never overlap
        if ax.get_xscale() == "log":
            ax.xaxis.set_minor_formatter(NullFormatter())
    stem.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    paths = []
    for ext in ("png", "svg"):
        path = stem.with_suffix(f".{ext}")
        fig.savefig(path, dpi=110)
        paths.append(path)
    plt.close(fig)
    return paths


def pareto(points: Sequence[Mapping], front: Sequence[Mapping], stem: str | Path, title: str,
           learned: Optional[Sequence[Mapping]] = None) -> list[Path]:
    """Wall time against position error (left) and, if given, training time against the
    learned-L difference (right). Hollow markers: an end point in another basin."""
    plt = _pyplot()
    ncols = 2 if learned else 1
    fig, axes = plt.subplots(1, ncols, figsize=(6.5 * ncols, 4.6), squeeze=False)
    ax = axes[0, 0]
    labels = list(dict.fromkeys(p["label"] for p in points))
    for i, label in enumerate(labels):
        mine = [p for p in points if p["label"] == label and math.isfinite(p["error"])]
        for basin, face in (("same", None), ("other", "none")):
            sel = [p for p in mine if p["basin"] == basin]
            if not sel:
                continue
            ax.loglog([p["wall_s"] for p in sel], [max(p["error"], _TINY) for p in sel],
                      _MARKERS[i % len(_MARKERS)], color=f"C{i % 10}", mfc=face, ms=6, alpha=0.85,
                      label=label if basin == "same" else f"{label} (other basin)")
    if front:
        ax.loglog([p["wall_s"] for p in front], [max(p["error"], _TINY) for p in front], "k-", lw=1.2,
                  label="Pareto front", zorder=0)
    ax.set(xlabel="wall time of the solve (s)", ylabel="position error vs reference (max per node)",
           title=f"{title}: relaxation")
    ax.legend(fontsize="x-small", loc="best")
    if learned:
        ax = axes[0, 1]
        solvers = list(dict.fromkeys(p["solver"] for p in learned if not p["solver"].startswith("reference")))
        for i, solver in enumerate(solvers):
            sel = [p for p in learned if p["solver"] == solver and p["halted"] != "failed"]
            bad = [p for p in learned if p["solver"] == solver and p["halted"] == "failed"]
            if sel:
                ax.loglog([p["wall_s"] for p in sel], [max(p["dL_vs_ref"], _TINY) for p in sel],
                          _MARKERS[i], color=f"C{i}", label=solver)
                for p in sel:
                    ax.annotate(f"{p['ftol']:.0e}", (p["wall_s"], max(p["dL_vs_ref"], _TINY)),
                                fontsize=6, xytext=(3, 2), textcoords="offset points")
            if bad:
                ax.loglog([p["wall_s"] for p in bad], [1.0] * len(bad), "x", color=f"C{i}",
                          label=f"{solver}: training failed (drawn at 1)")
        failed = [p for p in learned if p["solver"].startswith("reference") and p.get("message")]
        if failed:
            ax.text(0.5, 0.5, "reference training failed:\n" + str(failed[0]["message"])[:120],
                    transform=ax.transAxes, ha="center", va="center", fontsize=7, wrap=True)
        ax.set(xlabel="wall time of the training (s)", ylabel="max |L_learned - L_reference|",
               title=f"{title}: learning (labels: ftol)")
        ax.legend(fontsize="x-small")
    return _save(fig, Path(stem), plt)


def scaling(sizes: Sequence[float], series: Mapping[str, Sequence[float]], fits: Mapping[str, tuple],
            stem: str | Path, title: str, reference: Optional[Mapping[str, tuple]] = None) -> list[Path]:
    """Log-log time against edges per series; ``fits[name] = (exponent, prefactor)``;
    ``reference[name] = (sizes, times)`` drawn as grey crosses."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 6.4))
    for i, (name, times) in enumerate(series.items()):
        pts = [(n, t) for n, t in zip(sizes, times) if t is not None and t > 0]
        if not pts:
            continue
        xs, ys = zip(*pts)
        label = name
        if name in fits:
            b, a = fits[name]
            label = f"{name}: ~ E^{b:.2f}"
            ax.loglog(xs, [a * x ** b for x in xs], "-", color=f"C{i}", lw=0.8)
        ax.loglog(xs, ys, _MARKERS[i], color=f"C{i}", label=label)
    for name, (xs, ys) in (reference or {}).items():
        ax.loglog(xs, ys, "x", color="0.4", ms=8, label=name)
    ax.set(xlabel="edges E", ylabel="wall time (s)", title=title)
    ax.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.14))   # below: inside, it hides points
    return _save(fig, Path(stem), plt)


def series(curves: Mapping[str, tuple], stem: str | Path, title: str, xlabel: str, ylabel: str,
           logx: bool = False, logy: bool = True, hlines: Optional[Mapping[str, float]] = None) -> list[Path]:
    """One line per ``curves[name] = (xs, ys)``; optional labelled horizontal lines."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.3))
    for i, (name, (xs, ys)) in enumerate(curves.items()):
        pts = [(x, y) for x, y in zip(xs, ys) if y is not None and math.isfinite(y) and (y > 0 or not logy)]
        if pts:
            ax.plot(*zip(*pts), marker=_MARKERS[i % len(_MARKERS)], ms=3, lw=1, color=f"C{i % 10}", label=name)
    for j, (name, y) in enumerate((hlines or {}).items()):
        ax.axhline(y, color="0.5", ls="--", lw=0.8)
        ax.annotate(name, (0.01, y), xycoords=("axes fraction", "data"), fontsize=7, va="bottom")
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.legend(fontsize="small")
    return _save(fig, Path(stem), plt)
