"""What keeping the physics restart memory costs a remembering free relax: ``memory()``, its
encoding and one slot written (``physics_server/memory.py``), after a few learning steps of
the ``random`` scene and a free relax ahead, plus the body's size. Median of ``--repeat``.

    python benchmarks/bench_memory.py --size 10000 --repeat 200
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from physics_server import memory as memfile
from physics_server.measure import Physics
from physics_server.scenes import load_scene


def learned(size: int, steps: int) -> Physics:
    """``steps`` learning steps (free, clamped at eta 1, L += 0.5 (s_C - s_F) within range), then the next
    step's free state relaxed ahead (the starts of two steps kept)."""
    scene = load_scene("random", size=size, seed=1)
    task = scene.tasks()[0]
    physics = Physics(scene)
    for step in range(1, steps + 1):
        physics.begin_step(step)
        free = physics.relax_free(task)
        clamped = physics.relax_clamped(task, free, 1.0)
        g = physics.tunable
        L = physics.tunable_L + 0.5 * (clamped.s[g] - free.s[g])
        physics.set_tunable_L(np.clip(L, physics.net.L_min[g], physics.net.L_max[g]))
    physics.begin_step(steps + 1)
    physics.relax_free(task)
    return physics


def main(size: int, steps: int, repeat: int) -> None:
    physics = learned(size, steps)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "physics.mem"
        memfile.save_memory(path, dict(physics.memory(), run="r", fingerprint="f"))   # the file made
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            memfile.save_memory(path, dict(physics.memory(), run="r", fingerprint="f"))
            times.append(time.perf_counter() - t0)
        body = memfile.encode(dict(physics.memory(), run="r", fingerprint="f"))
    print(f"size {size}: memory() + encode + pwrite median {1e3 * statistics.median(times):.3f} ms "
          f"over {repeat}, body {len(body) / 1024:.1f} KiB")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=10000)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=200)
    args = parser.parse_args()
    main(args.size, args.steps, args.repeat)
