"""The run record's cost a step: a row with its per-edge columns in the JSON line against the
same row with them in ``edges.f64`` beside it (supervisor/runtime/record.py).

    python benchmarks/bench_record.py [--sizes 1000,5000,10000,100000] [--steps 6]

Per size, rows shaped like the in-process runner's (``StepRecord.as_dict``: L, L_before,
dL_requested, dL_done as lists of floats, the scalars) are written by ``RunRecord.write_step``
both ways, alternating row by row in one process (so a noisy machine hits both alike).
Prints, per way: ms a row (median and best), bytes on disk a row, what the record keeps in
``RunRecord.steps`` a row (its size as JSON), and ``read_steps`` ms a row; then the ratio inline / beside.
Both ways must read back the same rows (checked).
"""
from __future__ import annotations

import argparse
import json
import statistics
import os
import sys
import tempfile
import time
from pathlib import Path

if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from supervisor.runtime import record as rec  # noqa: E402


def rows(edges: int, steps: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    L = rng.uniform(0.1, 1.5, edges)
    out = []
    for step in range(1, steps + 1):
        dL = rng.normal(scale=1e-3, size=edges)
        out.append({"step": step, "task": "allostery", "error": float(rng.random()), "error_true": 0.1,
                    "errors": {"allostery": 0.1}, "residual": [0.1, 0.2], "contrast": 0.02,
                    "L": (L + dL).tolist(), "L_before": L.tolist(), "dL_requested": dL.tolist(),
                    "dL_done": dL.tolist(), "saturated": [], "slack": [], "alignment": None,
                    "fmax_free": 1e-11, "fmax_clamped": 1e-12, "nit_free": 3, "nit_clamped": 4, "halted": None})
        L = L + dL
    return out


def measure(edges: int, steps: int, root: Path) -> dict:
    data = rows(edges, steps)
    ways = {"inline": 10 ** 12, "beside": rec.INLINE_EDGES}
    records, times = {}, {w: [] for w in ways}
    kept = {}
    for way in ways:
        rec.INLINE_EDGES = ways[way]
        records[way] = rec.RunRecord(root / f"{way}-{edges}")
    for row in data:
        for way, limit in ways.items():  # alternating, row by row
            rec.INLINE_EDGES = limit
            t = time.perf_counter()
            records[way].write_step(row)
            times[way].append(time.perf_counter() - t)
    for way, record in records.items():
        record.close()
        kept[way] = sum(len(json.dumps(r)) for r in record.steps)  # what the record holds, as text
    out = {"edges": edges}
    for way in ways:
        directory = root / f"{way}-{edges}"
        size = sum(p.stat().st_size for p in directory.iterdir())
        t = time.perf_counter()
        back = rec.read_steps(directory)
        read = time.perf_counter() - t
        out[way] = {"median_ms": 1e3 * statistics.median(times[way]), "best_ms": 1e3 * min(times[way]),
                    "disk_bytes_row": size / steps, "kept_bytes_row": kept[way] / steps,
                    "read_ms_row": 1e3 * read / steps, "back": back}
    same = out["inline"].pop("back") == out["beside"].pop("back")  # the columns come last beside
    if not same:
        raise SystemExit(f"{edges} edges: the two records read back differently")
    rec.INLINE_EDGES = ways["beside"]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="1000,5000,10000,100000")
    ap.add_argument("--steps", type=int, default=6)
    args = ap.parse_args()
    print("| edges | way | ms a row, median | best | disk a row | RunRecord.steps a row (as JSON) | read_steps ms a row |")
    print("|---|---|---|---|---|---|---|")
    ratios = []
    with tempfile.TemporaryDirectory() as tmp:
        for edges in (int(s) for s in args.sizes.split(",")):
            res = measure(edges, args.steps, Path(tmp))
            for way in ("inline", "beside"):
                r = res[way]
                print(f"| {edges:,} | {way} | {r['median_ms']:.2f} | {r['best_ms']:.2f} | "
                      f"{r['disk_bytes_row'] / 1e6:.3f} MB | {r['kept_bytes_row'] / 1e6:.3f} MB | {r['read_ms_row']:.2f} |")
            ratios.append((edges, res["inline"]["median_ms"] / res["beside"]["median_ms"]))
    print()
    for edges, ratio in ratios:
        beside = "inline either way" if edges <= rec.INLINE_EDGES else "beside by default"
        print(f"{edges:,} edges: inline / beside, ms a row: {ratio:.1f}x ({beside})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
