"""The other two scenes of issue 24 with the temporal rule, over the bus (secured default)
against in process, through `clnet train` as a user runs it: the same L to the last bit
(the JSON summary's floats round-trip exactly) and the threshold reached on both paths."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest


def _train(args: list[str], transport: str) -> dict:
    r = subprocess.run([sys.executable, "-m", "supervisor.cli", "train", *args, "--rule", "temporal",
                        "--no-quantize", "--transport", transport, "--no-record", "--json", "--quiet"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("args, threshold", [
    (["motion-divider", "--seed", "1"], 0.1),
    (["random", "--size", "500", "--seed", "0"], 1e-4),
], ids=["motion-divider", "random-500"])
def test_the_bus_learns_the_in_process_L_with_the_temporal_rule(args, threshold):
    args = [*args, "--error-threshold", str(threshold)]
    inproc, bus = _train(args, "inproc"), _train(args, "zenoh")
    assert inproc["halted"] == bus["halted"] == "error-threshold"
    assert bus["error"] <= threshold and bus["periods"] == inproc["periods"]
    assert bus["L"] == inproc["L"]
