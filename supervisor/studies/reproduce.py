"""The paper's experiments, run by the system itself (docs/REPRODUCTION.md).

``python -m supervisor.studies.reproduce [--figures DIR] [--long]`` runs every experiment in process,
prints the figures as JSON lines and, when matplotlib is present, writes PNG charts. Each
function returns plain numbers so the tests (tests/test_reproduction.py) can run fast
versions of the same code.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from scipy.optimize import curve_fit

from physics_server.scenes import load_scene

from supervisor.runtime.inproc import RunResult, TrainConfig, run_configs, train

# the paper's table (true a, fit a, true alpha, fit alpha)
PAPER_MD = [(2.00, 2.25, 0.16, 0.13), (-1.00, -1.11, 0.32, 0.37), (0.70, 0.73, 0.48, 0.56),
            (-1.20, -1.23, 0.40, 0.49)]


# --- motion divider ----------------------------------------------------------------------------

def md_output(result: RunResult) -> tuple[np.ndarray, np.ndarray]:
    """(n, m_n): the measured y1 - y2/2 = a + residual at the free state of each step."""
    a = _md_a(result)
    n = np.arange(len(result.steps), dtype=float)
    m = np.array([a + s.residual[0] for s in result.steps])
    return n, m


def _md_a(result: RunResult) -> float:
    return float(result.tasks[0].split("=")[1])


def fit_md(n: np.ndarray, m: np.ndarray) -> tuple[float, float]:
    """Fit m_n = a + (m_0 - a) exp(-alpha n) (paper eq. A13 with nu t -> alpha n): (a, alpha)."""
    m0 = m[0]

    def model(n, a, alpha):
        return a + (m0 - a) * np.exp(-alpha * n)

    guess = (m[-1], 0.3)
    (a, alpha), _ = curve_fit(model, n, m, p0=guess, maxfev=10_000)
    return float(a), float(alpha)


def md_trials(noise: float = 0.1, quantize: bool = True, seed: int = 1, steps: Optional[int] = None,
              error_threshold: Optional[float] = None) -> list[dict]:
    """The four trials in a row without resetting L; fitted (a, alpha) of each."""
    scene = load_scene("motion-divider")
    configs = [TrainConfig.from_scene(scene, quantize, alpha=t["alpha"], task_set=t["task_set"], noise=noise,
                                      seed=seed, max_steps=steps, error_threshold=error_threshold)
               for t in scene.defaults["trials"]]
    out = []
    for result, paper in zip(run_configs(scene, configs), PAPER_MD):
        n, m = md_output(result)
        a_fit, alpha_fit = fit_md(n, m) if len(n) >= 3 else (float("nan"), float("nan"))
        out.append({"a": _md_a(result), "alpha": result.config.alpha, "a_fit": a_fit, "alpha_fit": alpha_fit,
                    "paper_a_fit": paper[1], "paper_alpha_fit": paper[3], "steps": len(result.steps),
                    "halted": result.halted, "L_start": result.L_initial, "L_end": result.L_final,
                    "n": n.tolist(), "m": m.tolist(), "L": [s.L for s in result.steps]})
    return out


def md_exact(alpha: float, eta: float, steps: int = 20, task_set: Optional[str] = None) -> np.ndarray:
    """Noise-free, continuous: the per-step error ratios (should all be 1 - alpha eta)."""
    scene = load_scene("motion-divider")
    cfg = TrainConfig.from_scene(scene, quantize=False, alpha=alpha, eta=eta, max_steps=steps,
                                 error_threshold=0.0, task_set=task_set)
    result = train(scene, cfg)
    return np.array([s.error_true for s in result.steps])


# --- symmetry ------------------------------------------------------------------------------------

def symmetry_runs(scene_name: str, seeds: Sequence[int], task_set: Optional[str] = None,
                  **overrides) -> list[RunResult]:
    out = []
    for seed in seeds:
        scene = load_scene(scene_name, seed=seed)
        out.append(train(scene, TrainConfig.from_scene(scene, task_set=task_set, seed=seed, **overrides)))
    return out


def asymmetry(L: Sequence[float]) -> tuple[float, float]:
    """(|L1 - L2|, |L4 - L5|)."""
    return abs(L[0] - L[1]), abs(L[3] - L[4])


def cost_drop(result: RunResult) -> float:
    """Initial cost over the lowest cost reached (steps' contrast and the final evaluation)."""
    costs = [s.contrast for s in result.steps] + [result.final.cost]
    return result.initial.cost / max(min(costs), 1e-300)


def one_output(alpha: float, steps: int, seed: int = 0, error_threshold: float = 1e-9) -> dict:
    """The one-output symmetry task (two alternating y_source values) at ``alpha``."""
    scene = load_scene("symmetry-sim", seed=seed)
    r = train(scene, TrainConfig.from_scene(scene, task_set="one-output", alpha=alpha, max_steps=steps,
                                            error_threshold=error_threshold, calibrate=False))
    c = np.array([s.contrast for s in r.steps])
    return {"alpha": alpha, "seed": seed, "steps": len(r.steps), "halted": r.halted,
            "message": r.halt.message if r.halt else r.failure,
            "cost_initial": r.initial.cost, "cost_final": r.final.cost,
            "jumps_10x": jumps(c, len(r.tasks)), "L_initial": r.L_initial, "L_final": r.L_final,
            "cost": c.tolist(), "L": [s.L for s in r.steps]}


def jumps(cost: np.ndarray, n_tasks: int, factor: float = 10.0, floor: float = 1e-13) -> int:
    """How often a task's cost rose by ``factor`` or more from its previous step (costs
    below ``floor`` are rounding, not learning, and are not counted)."""
    count = 0
    for k in range(n_tasks):
        series = np.asarray(cost[k::n_tasks])
        up = series[1:] >= factor * np.maximum(series[:-1], 0.0)
        count += int(np.sum(up & (series[1:] > floor)))
    return count


# --- nonlinear network ------------------------------------------------------------------------------

def nonlinear_runs(seeds: Sequence[int], variant: Optional[str] = None, quantize: bool = True,
                   **overrides) -> list[RunResult]:
    from physics_server.scenes import initial_L
    out = []
    for seed in seeds:
        scene = load_scene("nonlinear-39", seed=seed)
        L = initial_L(scene, None, variant) if variant else None
        out.append(train(scene, TrainConfig.from_scene(scene, quantize, seed=seed, **overrides), L=L))
    return out


def mean_error_drop(result: RunResult) -> float:
    first = np.mean(list(result.initial.errors.values()))
    last = np.mean(list(result.final.errors.values()))
    return float(first / last) if last > 0 else float("inf")


# --- the command -------------------------------------------------------------------------------------

def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m supervisor.studies.reproduce", description=__doc__)
    p.add_argument("--figures", metavar="DIR", help="write PNG charts here")
    p.add_argument("--long", action="store_true", help="also the 3000-step one-output runs")
    args = p.parse_args(argv)
    report = run_all(args.long)
    for key, value in report.items():
        print(json.dumps({key: _brief(value)}))
    if args.figures:
        from supervisor.studies import plots
        if plots.available():
            for path in plots.write_reproduction(report, Path(args.figures)):
                print(f"wrote {path}", file=sys.stderr)
    return 0


def run_all(long: bool) -> dict:
    report: dict = {}
    report["md_exact"] = {f"alpha={a},eta={e}": (md_exact(a, e)[1:] / md_exact(a, e)[:-1]).tolist()
                          for a, e in ((0.16, 1.0), (0.4, 0.5))}
    report["md_trials"] = md_trials()
    report["md_trials_noise_free"] = md_trials(noise=0.0, quantize=False, error_threshold=1e-3)
    sim = symmetry_runs("symmetry-sim", range(8), alpha=0.4, max_steps=15, error_threshold=0.0)
    report["symmetry_sim"] = [{"seed": i, "cost_drop": cost_drop(r), "asym_initial": asymmetry(r.L_initial),
                               "asym_final": asymmetry(r.L_final), "L_initial": r.L_initial,
                               "L_final": r.L_final, "cost": [s.contrast for s in r.steps],
                               "L": [s.L for s in r.steps]} for i, r in enumerate(sim)]
    lab = symmetry_runs("symmetry", range(5))
    report["symmetry_lab"] = [_lab(i, r) for i, r in enumerate(lab)]
    noisy = symmetry_runs("symmetry", range(3), noise=0.1)
    report["symmetry_lab_noisy"] = [_lab(i, r) for i, r in enumerate(noisy)]
    longer = symmetry_runs("symmetry", range(3), error_threshold=0.0, max_steps=10)
    report["symmetry_lab_on"] = [_lab(i, r) for i, r in enumerate(longer)]
    steps = 3000 if long else 400
    report["one_output"] = [one_output(a, steps, seed) for a in (2.0, 2.3, 2.5) for seed in (0, 1, 2)]
    try:
        nl = nonlinear_runs((1, 2, 3))
        report["nonlinear"] = [_nl(r) for r in nl]
        report["nonlinear_buckle"] = [_nl(r) for r in nonlinear_runs((1, 2, 3), variant="buckle",
                                                                     quantize=False, max_steps=60)]
        report["nonlinear_buckle_quantised"] = [_nl(r) for r in nonlinear_runs((1, 2, 3), variant="buckle")]
    except (KeyError, ValueError) as exc:  # scene not built
        report["nonlinear"] = {"error": str(exc)}
    return report


def _lab(seed: int, r: RunResult) -> dict:
    return {"seed": seed, "steps": len(r.steps), "halted": r.halted, "error_final": r.final.errors,
            "asym_final": asymmetry(r.L_final), "cost_drop": cost_drop(r),
            "L3_drift": r.L_final[2] - r.L_initial[2], "L": [s.L for s in r.steps],
            "cost": [s.contrast for s in r.steps] + [r.final.cost]}


def _nl(r: RunResult) -> dict:
    from physics_server.scenes import load_scene as _load
    l7 = _load("nonlinear-39", seed=r.config.seed).edge_names.get("L7")
    return {"seed": r.config.seed, "steps": len(r.steps), "halted": r.halted,
            "message": r.halt.message if r.halt else r.failure,
            "halt_edges": list(r.halt.edges) if r.halt else [],
            "L7_index": r.tunable.index(l7) if l7 in r.tunable else None,
            "error_initial": r.initial.errors, "error_final": r.final.errors,
            "mean_error_drop": mean_error_drop(r), "L_initial": r.L_initial, "L_final": r.L_final,
            "errors": [(s.step, s.task, s.error) for s in r.steps],
            "updates": [(s.step, s.task, s.dL_done) for s in r.steps], "slack": [s.slack for s in r.steps]}


def _brief(value):
    """Drop the long per-step lists from the printed report."""
    skip = {"n", "m", "L", "cost", "errors", "updates", "slack"}
    if isinstance(value, list):
        return [_brief(v) for v in value]
    if isinstance(value, dict):
        return {k: _brief(v) for k, v in value.items() if k not in skip}
    return value


if __name__ == "__main__":
    sys.exit(main())
