"""How long `clnet train --transport zenoh` takes to exit after a SIGTERM (or Ctrl-C).

    python benchmarks/bench_launcher_stop.py               # 5 runs, every component healthy
    python benchmarks/bench_launcher_stop.py --stuck       # the supervisor and agent 0 frozen

A secured symmetry-sim bus run that would go on for ever (1e5 steps, no threshold) is
started in a temp dir of its own (TMPDIR); once the launcher has said ``clnet: run ...`` and
the supervisor and agent 0 have their SIGTERM handlers in place (/proc/PID/status, SigCgt),
the launcher is sent the signal and timed until it has exited. ``--stuck`` first SIGSTOPs
the supervisor and agent 0: a wrap-up that never ends, which only the launcher's SIGKILL
after each one's grace can end (supervisor/runtime/launcher.py, ``Stack.interrupt``). Each
child runs in that temp dir (so PYTHONPATH picks the tree: an A/B). Each run says its exit time and status, whether the run's directory was left, and the load.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ENDLESS = ["symmetry-sim", "--transport", "zenoh", "--steps", "100000", "--error-threshold", "1e-300",
           "--alpha", "0.0005", "--no-quantize", "--no-record"]
FROZEN = ("supervisor", "agent-0")


def _catches_sigterm(pid: int) -> bool:
    with open(f"/proc/{pid}/status", encoding="ascii") as fh:
        mask = next(line for line in fh if line.startswith("SigCgt:")).split()[1]
    return bool(int(mask, 16) >> (signal.SIGTERM - 1) & 1)


def _wait(condition, what: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise SystemExit(f"bench_launcher_stop: {what} within {timeout:g} s")
        time.sleep(0.05)


def one_run(sig: int, stuck: bool) -> dict:
    """One launcher started, signalled and timed; the figures of that run."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-stop-"))
    err = tmp / "launcher.err"
    try:
        with err.open("wb") as fh:
            proc = subprocess.Popen([sys.executable, "-m", "supervisor.cli", "train", *ENDLESS], cwd=tmp,
                                    stdout=subprocess.DEVNULL, stderr=fh, stdin=subprocess.DEVNULL,
                                    env={**os.environ, "TMPDIR": str(tmp)}, start_new_session=True)
        try:
            _wait(lambda: "clnet: run " in err.read_text(errors="replace") or proc.poll() is not None,
                  "the run did not start")
            (work,) = tmp.glob("clnet-train-*")
            children = json.loads((work / "owner.json").read_text())["children"]
            frozen = [int(children[name][0]) for name in FROZEN]
            _wait(lambda: all(_catches_sigterm(pid) for pid in frozen), "the handlers were not in place")
            for pid in frozen if stuck else ():
                os.kill(pid, signal.SIGSTOP)
            start = time.monotonic()
            os.kill(proc.pid, sig)
            code = proc.wait(600)
            took = time.monotonic() - start
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        return {"exit_s": round(took, 2), "code": code, "left": [p.name for p in tmp.glob("clnet-*")],
                "load": os.getloadavg()[0]}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5, help="runs, one after another (default 5)")
    parser.add_argument("--stuck", action="store_true", help="SIGSTOP the supervisor and agent 0 first")
    parser.add_argument("--signal", choices=("TERM", "INT"), default="TERM", help="what the launcher is sent")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    sig = signal.SIGTERM if args.signal == "TERM" else signal.SIGINT
    for k in range(args.runs):
        got = one_run(sig, args.stuck)
        print(f"run {k + 1}: exit {got['exit_s']:.2f} s after SIG{args.signal} (status {got['code']}), "
              f"directories left {got['left'] or 'none'}, load {got['load']:.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
