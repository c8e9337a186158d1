"""One in-process learning step of the shipped `random` scene: the agent bank against one
EdgeAgent per edge, alternating in one process (so a noisy machine hits both alike).

    python benchmarks/bench_step.py --size 5000 --steps 6 [--rounds 2]

Calibration and the alignment diagnostic are off (they are not the step's own work); the
first step is a warm-up. Prints ms per step for each path and their ratio.
"""
from __future__ import annotations

import argparse
import time

from physics_server.scenes import load_scene
from supervisor.runtime import bank_port
from supervisor.runtime.inproc import TrainConfig, build

PATHS = {"bank": 1, "per-edge": 10**12}  # BANK_MIN_EDGES that forces each path


def ms_per_step(scene, cfg: TrainConfig, min_edges: int, steps: int) -> float:
    bank_port.BANK_MIN_EDGES = min_edges
    trainer = build(scene, cfg)
    trainer.configure()
    trainer.step()  # warm-up: first solves, factorisation patterns
    started = time.perf_counter()
    for _ in range(steps - 1):
        trainer.step()
    return 1e3 * (time.perf_counter() - started) / (steps - 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=5000)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    scene = load_scene("random", size=args.size, seed=0)
    cfg = TrainConfig.from_scene(scene, max_steps=args.steps + 1, diagnostics=False, calibrate=False,
                                 error_threshold=1e-30)
    for k in range(args.rounds):
        times = {name: ms_per_step(scene, cfg, m, args.steps) for name, m in PATHS.items()}
        print(f"round {k + 1}: {args.size} edges: " + ", ".join(f"{n} {t:.1f} ms/step" for n, t in times.items())
              + f"; per-edge / bank = {times['per-edge'] / times['bank']:.2f}", flush=True)


if __name__ == "__main__":
    main()
