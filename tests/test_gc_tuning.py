"""edge_agent.bus.gc_tuning: what a component's process runs with (each case in a fresh interpreter)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import gc, json, weakref
from edge_agent.bus import gc_tuning
before = gc.get_threshold()
kept = [object() for _ in range(10)]   # alive at start-up: frozen
changed = gc_tuning.tune()
class Node:
    pass
a, b = Node(), Node()
a.other, b.other = b, a                # a cycle made after tune(): still garbage to collect
gone = []
weakref.finalize(a, gone.append, True)
del a, b
gc.collect()
print(json.dumps({"before": before, "after": gc.get_threshold(), "changed": changed,
                  "frozen": gc.get_freeze_count(), "cycle_collected": gone == [True]}))
"""


def probe(**env: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True, cwd=ROOT,
                         env={**os.environ, **env})
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_tune_freezes_start_up_and_collects_less_often_but_still_collects() -> None:
    from edge_agent.bus.gc_tuning import THRESHOLDS
    got = probe(CLNET_GC="")
    assert got["changed"] is True
    assert tuple(got["after"]) == THRESHOLDS != tuple(got["before"])
    assert got["frozen"] > 10            # start-up's objects (the probe's ten among them)
    assert got["cycle_collected"]        # cyclic garbage made later is still freed


def test_clnet_gc_default_keeps_cpythons_settings() -> None:
    got = probe(CLNET_GC="default")
    assert got["changed"] is False
    assert got["after"] == got["before"] and got["frozen"] == 0
    assert got["cycle_collected"]
