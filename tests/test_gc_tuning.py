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


EARLY = """
import gc, json, sys
from edge_agent.bus import gc_tuning
changed = gc_tuning.early() if sys.argv[1] == "early" else None
before = [s["collections"] for s in gc.get_stats()]
kept = [[i] for i in range(30000)]    # what imports build: containers, none of them garbage
after = [s["collections"] for s in gc.get_stats()]
print(json.dumps({"changed": changed, "young": after[0] - before[0], "threshold": gc.get_threshold()}))
"""


def early(how: str, **env: str) -> dict:
    out = subprocess.run([sys.executable, "-c", EARLY, how], capture_output=True, text=True, check=True, cwd=ROOT,
                         env={**os.environ, **env})
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_early_collects_start_up_s_imports_as_rarely_as_tune_will() -> None:
    from edge_agent.bus.gc_tuning import THRESHOLDS
    plain, raised = early("plain", CLNET_GC=""), early("early", CLNET_GC="")
    assert plain["young"] >= 30                        # CPython's 700: about one each 700 containers
    assert raised["changed"] is True and tuple(raised["threshold"]) == THRESHOLDS
    assert raised["young"] <= 30000 // THRESHOLDS[0] + 1
    kept = early("early", CLNET_GC="default")
    assert kept["changed"] is False and kept["young"] == plain["young"]
