"""The temporal rule beside the contrastive one, in process (docs/TEMPORAL.md, BENCHMARKS.md).

    python benchmarks/bench_temporal.py [--charts docs/figures]

Prints, per scene, steps (contrastive) and periods (temporal) to the threshold, relaxations,
wall time, samples a period and the teacher's work, as a Markdown table; with --charts also
writes temporal-vs-contrastive.png (symmetry-sim) and temporal-range.png (plot extra)."""
from __future__ import annotations

import argparse
import os
import sys

if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from physics_server.scenes import load_scene  # noqa: E402
from supervisor.studies.temporal import compare_rules, first_below, range_against_timescales  # noqa: E402

SCENES = (("symmetry-sim", dict(seed=1), 1e-3), ("motion-divider", dict(seed=1), 0.1),
          ("random", dict(size=500, seed=0), 1e-4))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--charts", metavar="DIR", help="write the two charts into DIR")
    args = ap.parse_args()
    print("| scene | error from -> threshold | contrastive: steps, relaxations, wall s, work | "
          "temporal: periods, relaxations, wall s, work | samples a period | learning range |")
    print("|---|---|---|---|---|---|")
    first = None
    for name, options, threshold in SCENES:
        report = compare_rules(load_scene(name, **options), threshold)
        first = first or report
        cells = []
        for rule in ("contrastive", "temporal"):
            rows = report[rule]["rows"]
            n = first_below(rows, threshold, "relaxes")
            done = [r for r in rows if r["relaxes"] <= (n if n is not None else rows[-1]["relaxes"])]
            last = done[-1]
            cells.append(f"{len(done)}, {last['relaxes']}, {last['wall_s']:.2f}, {last['work']:.3g}"
                         + ("" if n is not None else " (not reached)"))
        lo, hi = report["temporal"]["learning_range"]
        e0 = report["contrastive"]["rows"][0]["error"]
        print(f"| {name} | {e0:.3g} -> {threshold:g} | {cells[0]} | {cells[1]} | "
              f"{report['temporal']['samples_per_period']} | {lo:.2g} to {hi:.2g} |")
    ranges = range_against_timescales()
    print("\n| tau_s / tau_f | learning range of |s_C - s_F| / theta | decades |")
    print("|---|---|---|")
    for r in ranges:
        print(f"| {r['ratio']:g} | {r['low']:.3g} to {r['high']:.3g} | {r['width_decades']:.2f} |")
    if args.charts:
        from supervisor.studies.plots import write_temporal_study
        for path in write_temporal_study(first, ranges, args.charts):
            print(f"wrote {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
