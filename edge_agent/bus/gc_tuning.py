"""Garbage-collector settings for a long-running component (stdlib only: the agent's promise).

A learning step allocates containers in bursts: decoded batches, per-edge lists of 10^4
floats, step records. With CPython's default thresholds (700, 10, 10) the supervisor of a
10^4-edge run over eight namespaces collected 363 times in generation 0, 33 in 1 (3 ms
each) and 3 times in full (34 ms each) over 52 steps, the physics server 161 / 15 / 1
(BENCHMARKS.md, "Garbage collection"): about 7 ms a step of collections on the step's path.

``tune()`` freezes what start-up built (imports, the scene, the network: never garbage, so
no collection need walk it again) and collects the young generation less often. Reference
counting still frees everything that forms no cycle at once; only cyclic garbage waits for
a collection, and the thresholds bound how many allocations it waits. ``CLNET_GC=default``
keeps CPython's own settings (for comparisons).
"""
from __future__ import annotations

import gc
import os

THRESHOLDS = (20_000, 50, 100)   # generation 0 every 20,000 net container allocations (CPython: 700)


def early() -> bool:
    """At the start of an entry point's ``main``, before its late imports: collect the young
    generation as rarely as ``tune`` will. Start-up's imports build tens of thousands of
    containers, none of them garbage, and CPython's thresholds walk them again and again
    (the physics server's imports: 65 young and 5 middle collections, 28 of their 226 ms of
    CPU at load 20). To its session: physics server 72 / 6 -> 29 / 2 collections, supervisor
    69 / 6 -> 39 / 3, agent 40 / 3 -> 33 / 2 (most of an agent's imports are its module's
    own, before ``main``). ``tune`` then collects once and freezes what they built. False
    (nothing changed) when ``CLNET_GC`` is "default"."""
    if os.environ.get("CLNET_GC", "").lower() == "default":
        return False
    gc.set_threshold(*THRESHOLDS)
    return True


def tune() -> bool:
    """Freeze the objects alive now and set ``THRESHOLDS``; False (nothing changed) when
    ``CLNET_GC`` is "default". Call it once start-up is done, before the steps."""
    if os.environ.get("CLNET_GC", "").lower() == "default":
        return False
    gc.collect()   # what start-up left as garbage goes now, not frozen with the rest
    gc.freeze()
    gc.set_threshold(*THRESHOLDS)
    return True
