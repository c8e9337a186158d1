"""Matplotlib adapter (the ``plot`` extra): PNG charts of a run record.

Only this module imports matplotlib; ``available()`` says whether it can. Charts: the
output error per task (log scale), the tunable L (quantile bands for many edges) and the
cost C = U_C - U_F (log scale), each against the number of updates applied (plot_run).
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


class ChartsInterrupted(KeyboardInterrupt):
    """Ctrl-C while the charts were drawn: ``written`` are whole, the rest were not begun or
    were dropped unfinished (a chart is saved under a temporary name, then renamed)."""

    def __init__(self, written: Sequence[Path], total: int):
        super().__init__(f"{len(written)} of {total} charts drawn")
        self.written, self.total = list(written), total


def plot_run(steps: Sequence[Mapping], out_dir: str | Path, title: str = "",
             edge_labels: Optional[Sequence[str]] = None, prefix: str = "", unit: str = "",
             threshold: Optional[float] = None, final: Optional[Mapping] = None, named: Sequence[int] = (),
             energy_unit: str = "") -> list[Path]:
    """Write error.png, L.png and cost.png (with ``prefix``) into ``out_dir``; return the paths.

    The x axis is the number of updates applied: a step's error and cost are measured in its
    free state, before its update (x = step - 1); its L is after it (x = step), so the last L
    is the final one; ``final`` (a summary: error_final, cost_final) adds the error and cost
    after the last update. ``unit`` labels lengths (cm; "" for simulation units),
    ``threshold`` is drawn on the error chart, ``named`` edges (indices into the tunable
    edges) are drawn by name where many edges are drawn as quantile bands."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    charts = (("error", lambda: _error_chart(plt, steps, title, unit, threshold, final)),
              ("L", lambda: _L_chart(plt, steps, title, unit, edge_labels, named)),
              ("cost", lambda: _cost_chart(plt, steps, title, energy_unit, final)))
    written: list[Path] = []
    try:
        for name, draw in charts:
            written.append(_save(draw(), out / f"{prefix}{name}.png", plt))
    except KeyboardInterrupt:
        plt.close("all")
        raise ChartsInterrupted(written, len(charts)) from None
    return written


UPDATES = "updates applied (L after each update)"
MAX_LEGEND = 12    # more edges than this are drawn as quantile bands and a few named lines
NAMED_LINES = 5    # lines drawn over the bands: the named edges, else the most changed


def _in(unit: str, what: str = "simulation units", scale: str = "") -> str:
    """"(cm)", "(simulation units)", "(cm, log scale)"."""
    return f"({unit or what}{', ' + scale if scale else ''})"


def _updates(step: Mapping, after: bool) -> int:
    """Updates applied when a row's quantity holds: after its update (L), or before (error)."""
    return int(step["step"]) - (0 if after else 1)


def _error_chart(plt, steps, title, unit, threshold, final):
    fig, ax = plt.subplots(figsize=(6, 4))
    tasks = list(dict.fromkeys(s["task"] for s in steps))
    last = _updates(steps[-1], after=True)
    for k, task in enumerate(tasks):
        pts = [(_updates(s, False), s["error"]) for s in steps if s["task"] == task and s["error"] and s["error"] > 0]
        end = (final or {}).get("error_final", {}).get(task)
        if end is not None and end > 0:
            pts.append((last, end))  # after the last update: the final value
        if pts:
            ax.semilogy(*zip(*pts), marker=".", color=f"C{k}", label=f"task {task}")
    if threshold:
        ax.axhline(threshold, color="gray", ls="--", lw=1, label=f"threshold {threshold:g}{' ' + unit if unit else ''}")
    ax.set(xlabel="updates applied (each error measured before the next update)",
           ylabel=f"output error {_in(unit, scale='log scale')}", title=f"{title} error".strip())
    ax.legend(fontsize="small")
    return fig


def _L_chart(plt, steps, title, unit, edge_labels, named):
    import numpy as np
    fig, ax = plt.subplots(figsize=(6, 4))
    x = [_updates(steps[0], False)] + [_updates(s, True) for s in steps]
    L0 = np.asarray(steps[0]["L_before"] if steps[0].get("L_before") is not None else steps[0]["L"], dtype=float)
    width = len(L0)
    labels = list(edge_labels or [f"L{i + 1}" for i in range(width)])

    def rows():  # streamed: at 10^5 edges a run's rows do not fit in memory together
        yield L0
        for step in steps:
            yield np.asarray(step["L"], dtype=float)
    if width <= MAX_LEGEND:
        kept = list(rows())
        for i in range(width):
            ax.plot(x, [r[i] for r in kept], marker="." if len(x) < 60 else None, label=labels[i])
        ax.set(xlabel=UPDATES, ylabel=f"turnbuckle length L {_in(unit)}", title=f"{title} L".strip())
        ax.legend(fontsize="small", ncol=2)
        return fig
    q = np.array([np.nanpercentile(r - L0, (0, 10, 50, 90, 100)) for r in rows()])  # (steps + 1, 5)
    ax.fill_between(x, q[:, 0], q[:, 4], color="C0", alpha=0.15, lw=0, label="min-max")
    ax.fill_between(x, q[:, 1], q[:, 3], color="C0", alpha=0.35, lw=0, label="10-90 %")
    ax.plot(x, q[:, 2], color="C0", lw=1.5, label="median")
    lines = list(named)[:NAMED_LINES] if named else _most_changed(list(rows()), NAMED_LINES)
    picked = np.array([r[lines] - L0[lines] for r in rows()])  # (steps + 1, lines)
    for k, i in enumerate(lines):
        ax.plot(x, picked[:, k], color=f"C{k + 1}", lw=1, label=labels[i])
    ax.set(xlabel=UPDATES, ylabel=f"L - L at the start {_in(unit)}", title=f"{title} L: {width} edges, quantiles".strip())
    ax.legend(fontsize="x-small", ncol=2)
    return fig


def _most_changed(L: Sequence[Sequence[float]], limit: int) -> list[int]:
    """Indices of the (at most ``limit``) edges whose L moved most over the run, in edge order."""
    if not L:
        return []
    width = len(L[0])
    if width <= limit:
        return list(range(width))
    import numpy as np
    low = np.full(width, np.inf)
    high = np.full(width, -np.inf)
    for row in L:  # row by row: at 10^5 edges the whole (steps, edges) array is 0.8 GB a 1,000 steps
        values = np.asarray(row, dtype=float)
        np.fmin(low, values, out=low)
        np.fmax(high, values, out=high)
    span = np.nan_to_num(high - low, nan=0.0, neginf=0.0)
    return sorted(int(i) for i in np.argsort(-span, kind="stable")[:limit])


def _cost_chart(plt, steps, title, energy_unit, final):
    fig, ax = plt.subplots(figsize=(6, 4))
    pts = [(_updates(s, False), s["contrast"]) for s in steps if s["contrast"] is not None and s["contrast"] > 0]
    end = (final or {}).get("cost_final")
    if end is not None and end > 0 and pts:
        pts.append((_updates(steps[-1], True), end))  # after the last update (every task's, summed)
    if pts:
        ax.semilogy(*zip(*pts), marker=".", color="k")
    ax.set(xlabel="updates applied (each cost measured before the next update)",
           ylabel=f"cost C = U_C - U_F {_in(energy_unit, 'energy units', 'log scale')}", title=f"{title} cost".strip())
    return fig


def _save(fig, path: Path, plt) -> Path:
    """Saved whole or not at all: drawn to a temporary name, then renamed."""
    import os
    part = path.with_name(path.name + ".part")
    try:
        fig.tight_layout()
        fig.savefig(part, dpi=110, format="png")
        os.replace(part, path)
    finally:
        part.unlink(missing_ok=True)
        plt.close(fig)
    return path


# --- the paper's figures, from supervisor.studies.reproduce.run_all() ------------------------------------

def write_reproduction(report: Mapping, out_dir: str | Path) -> list[Path]:
    """One PNG per experiment of docs/REPRODUCTION.md; returns the paths written."""
    plt = _pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, draw in (("md_trials", _md), ("symmetry_sim", _sym_sim), ("symmetry_lab", _sym_lab),
                       ("one_output", _one_output),
                       ("nonlinear", _nonlinear), ("nonlinear_buckle", _buckle)):
        if name in report and isinstance(report[name], list) and report[name]:
            fig = draw(plt, report)
            paths.append(_save(fig, out / f"{name}.png", plt))
    return paths


def _md(plt, report):
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    offset = 0
    for t in report["md_trials"]:
        n = [offset + k for k in t["n"]]
        ax.plot(n, t["m"], "o", ms=4, label=f"a={t['a']:+.2f}, alpha={t['alpha']:.2f}")
        if t["a_fit"] == t["a_fit"]:  # not NaN
            import numpy as np
            k = np.linspace(0, t["n"][-1], 50)
            fit = t["a_fit"] + (t["m"][0] - t["a_fit"]) * np.exp(-t["alpha_fit"] * k)
            ax.plot(offset + k, fit, "r-", lw=1)
        ax.hlines(t["a"], n[0], n[-1], colors="gray", linestyles="dashed", lw=1)
        L = t["L"]
        bx.plot(n, [row[0] for row in L], "C1.-")
        bx.plot(n, [row[1] for row in L], "C2.-")
        offset = n[-1] + 1
    ax.set(ylabel="measured y1 - y2/2 (cm)", title="motion divider: four trials, L not reset (red: fits)")
    ax.legend(fontsize="x-small")
    bx.set(xlabel="step", ylabel="L1 (orange), L2 (green) / cm")
    return fig


def _sym_sim(plt, report):
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    first = report["symmetry_sim"][0]
    for i in range(5):
        ax.plot([row[i] for row in first["L"]], ".-", label=f"L{i + 1}")
    ax.set(xlabel="step", ylabel="L", title=f"symmetry-sim, seed {first['seed']}, alpha 0.4")
    ax.legend(fontsize="small")
    for run in report["symmetry_sim"]:
        bx.semilogy([c for c in run["cost"] if c > 0], ".-", lw=0.8, label=f"seed {run['seed']}")
    bx.set(xlabel="step", ylabel="cost C = U_C - U_F", title="cost, 8 detuned starts")
    bx.legend(fontsize="x-small", ncol=2)
    return fig


def _sym_lab(plt, report):
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    run = report.get("symmetry_lab_noisy", report["symmetry_lab"])[0]
    for i in range(5):
        ax.plot([row[i] for row in run["L"]], ".-", label=f"L{i + 1}")
    ax.set(xlabel="step", ylabel="L (cm)", title=f"symmetry (lab units), seed {run['seed']}, 0.1 cm noise")
    ax.legend(fontsize="small")
    for key, style in (("symmetry_lab", "-"), ("symmetry_lab_on", ":")):
        for r in report.get(key, []):
            bx.semilogy([c for c in r["cost"] if c > 0], style, marker=".", lw=0.8,
                        label=f"seed {r['seed']}" + (" (no threshold)" if key.endswith("_on") else ""))
    bx.set(xlabel="step", ylabel="cost C (N cm)", title="cost, half-turn turnbuckles, noise off")
    bx.legend(fontsize="x-small", ncol=2)
    return fig


def _one_output(plt, report):
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    for run in report["one_output"]:
        if run["seed"] != 0:
            continue
        ax.semilogy([max(c, 1e-17) for c in run["cost"]], lw=0.6, label=f"alpha {run['alpha']} ({run['halted']})")
        if run["alpha"] == 2.3:
            for i in range(5):
                bx.plot([row[i] for row in run["L"]], lw=0.8, label=f"L{i + 1}")
    ax.set(xlabel="step", ylabel="cost (per step, tasks alternate)", title="one-output symmetry, seed 0")
    ax.legend(fontsize="small")
    bx.set(xlabel="step", ylabel="L", title="alpha 2.3 (overtraining)")
    bx.legend(fontsize="small")
    return fig


def _nonlinear(plt, report):
    runs = report["nonlinear"]
    fig, axes = plt.subplots(1, len(runs), figsize=(4 * len(runs), 3.5), sharey=True)
    for k, (ax, run) in enumerate(zip(list(axes) if len(runs) > 1 else [axes], runs)):
        for task, color in zip(sorted(run["error_initial"]), ("C0", "C1")):
            pts = [(s, e) for s, t, e in run["errors"] if t == task]
            ax.semilogy(*zip(*pts), "o-", color=color, ms=3, label=task)
        ax.set(xlabel="step", title=f"trial {k + 1}: {run['halted']}")
    axes[0].set_ylabel("output error (cm)")
    axes[0].legend(fontsize="small")
    return fig


def _buckle(plt, report):
    runs = report["nonlinear_buckle"]
    run = next((r for r in runs if r["halted"] == "diverged"), runs[0])  # the failure is what it shows
    fig, ax = plt.subplots(figsize=(6, 4))
    edges = run.get("halt_edges") or []
    index = run.get("L7_index", 6)
    for task, marker in (("task1", "o"), ("task2", "s")):
        pts = [(s, u[index]) for s, t, u in run["updates"] if t == task]
        if pts:
            ax.plot(*zip(*pts), marker + "-", label=f"L7 update, {task}")
    ax.axhline(0, color="gray", lw=0.5)
    named = f" (edge {', '.join(map(str, edges))})" if edges else ""
    seed = f", seed {run['seed']}" if run.get("seed") is not None else ""
    ax.set(xlabel="step", ylabel="dL of L7 (cm)", title=f"L7 starts too long{seed}: {run['halted']}{named}")
    ax.legend(fontsize="small")
    return fig


def write_temporal_study(compare: Mapping, ranges: Sequence[Mapping], out_dir: str | Path) -> list[Path]:
    """docs/TEMPORAL.md's charts: error against relaxations and against the teacher's work for
    both rules (supervisor/studies/temporal.py), and the learning range against tau_s / tau_f."""
    plt = _pyplot()
    out, paths = Path(out_dir), []
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for rule, style in (("contrastive", "o-"), ("temporal", ".-")):
        rows = compare[rule]["rows"]
        for ax, key in zip(axes, ("relaxes", "work")):
            ax.semilogy([r[key] for r in rows], [r["error"] for r in rows], style, label=rule, markersize=4)
    for ax, label in zip(axes, ("relaxations of the network (both rules)", "teacher's work (scene energy units)")):
        ax.axhline(compare["threshold"], color="grey", linestyle="--", linewidth=1, label="threshold")
        ax.set_xlabel(label)
        ax.set_ylabel("output error before the update (scene length units)")
        ax.legend()
    fig.suptitle(f"{compare['scene']}: coupled learning with phases against the temporal rule")
    paths.append(_save(fig, out / "temporal-vs-contrastive.png", plt))
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ratio = [r["ratio"] for r in ranges]
    ax.fill_between(ratio, [r["low"] for r in ranges], [r["high"] for r in ranges], alpha=0.3,
                    label="update >= alpha |s_C - s_F| / 2")
    ax.loglog(ratio, [r["low"] for r in ranges], "k-", linewidth=1)
    ax.loglog(ratio, [r["high"] for r in ranges], "k-", linewidth=1)
    ax.set_xlabel("tau_s / tau_f  (tau_K their geometric mean)")
    ax.set_ylabel("|s_C - s_F| / theta")
    ax.set_title("learning range of the temporal rule")
    ax.legend(loc="upper left")
    paths.append(_save(fig, out / "temporal-range.png", plt))
    return paths
