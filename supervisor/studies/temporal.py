"""The temporal rule beside the contrastive one (docs/TEMPORAL.md): error against the
relaxations, the wall time and the teacher's work for both rules on one scene, and the
learning range against tau_s / tau_f (the paper's Fig. 4C, qualitatively)."""
from __future__ import annotations

import math
import time
from typing import Optional, Sequence

from edge_agent.core.temporal import TemporalParams, learning_range
from supervisor.runtime.inproc import TrainConfig, train
from supervisor.runtime.temporal import TemporalConfig, train_temporal


def compare_rules(scene, threshold: float, max_periods: int = 400) -> dict:
    """Both rules from the same start on continuous turnbuckles, to ``threshold``. Per row:
    the error before the row's update, relaxations and wall time so far, and the teacher's
    work so far (contrastive: U_C - U_F a step, the work of clamping; temporal: the energy
    the drive puts in between ticks)."""
    t0 = time.perf_counter()
    rows_c, clock = [], [t0]

    def on_step(rec) -> None:
        clock.append(time.perf_counter())
    contrastive = train(scene, TrainConfig.from_scene(scene, quantize=False, error_threshold=threshold,
                                                      diagnostics=False), on_step=on_step)
    work = 0.0
    for i, rec in enumerate(contrastive.steps):
        work += max(0.0, rec.contrast)
        rows_c.append({"error": rec.error, "relaxes": 2 * (i + 1), "wall_s": clock[i + 1] - t0, "work": work})
    t1 = time.perf_counter()
    rows_t, stamps = [], []
    temporal = train_temporal(scene, TemporalConfig.from_scene(scene, quantum=0.0, error_threshold=threshold,
                                                               max_periods=max_periods),
                              on_period=lambda rec: stamps.append(time.perf_counter()))
    work = 0.0
    for i, rec in enumerate(temporal.periods):
        work += rec.work
        rows_t.append({"error": rec.error, "relaxes": rec.relaxes * (i + 1), "wall_s": stamps[i] - t1, "work": work})
    return {"scene": scene.name, "threshold": threshold,
            "contrastive": {"rows": rows_c, "halted": contrastive.halted, "steps": len(rows_c)},
            "temporal": {"rows": rows_t, "halted": temporal.halted, "periods": len(rows_t),
                         "params": temporal.params.as_dict(), "learning_range": list(temporal.learning_range),
                         "samples_per_period": temporal.samples // max(1, len(rows_t))}}


def range_against_timescales(ratios: Sequence[float] = (3, 10, 30, 100, 1e3, 1e4, 1e5, 1e6),
                             theta: float = 1.0, efficiency: float = 0.5) -> list[dict]:
    """The learning range of |s_C - s_F| (update >= ``efficiency`` of alpha |s_C - s_F|) for
    tau_s / tau_f = ratio, tau_K their geometric mean (tau_f = 1)."""
    out = []
    for r in ratios:
        tau_K = math.sqrt(r)
        p = TemporalParams(tau_s=float(r), tau_f=1.0, tau_K=tau_K, theta=theta, rate=1.0 / tau_K)
        lo, hi = learning_range(p, efficiency=efficiency, decades=10.0)
        out.append({"ratio": float(r), "tau_K": tau_K, "low": lo, "high": hi,
                    "width_decades": (math.log10(hi / lo) if lo == lo and hi > lo else 0.0)})
    return out


def first_below(rows: Sequence[dict], threshold: float, key: str) -> Optional[float]:
    for row in rows:
        if row["error"] <= threshold:
            return row[key]
    return None
