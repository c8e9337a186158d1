"""Emergency stop latency: from `clnet stop RUN` to the fake motor controller's ``STOP`` line.

    python benchmarks/bench_estop.py                 # 5 edges, 7 repetitions each way
    python benchmarks/bench_estop.py --edges 10 --repeats 11

A Zenoh router on loopback and one agent process per edge (``python -m edge_agent``, the
``serial`` template) on fake controllers (``edge_agent.actuators.pty_device.PtyMotor``, a
pty each) that stall: each agent is configured, given its free length and its clamped
length, and is then waiting in a MOVE the motor never finishes. Then, timed until the last
motor has received ``STOP`` (the time its pty thread read the line):

(a) the command: ``clnet stop RUN --connect ... --wait 0`` spawned as a new process (its
    Python start-up, imports and Zenoh session included: what an operator sees);
(b) the message alone: ``stop`` put on an open session (what the supervisor's Ctrl-C or
    SIGTERM costs, and the bus part of (a));
(c) for scale, the command's start-up alone: ``clnet stop --help`` from spawn to exit
    (Python, clnet's imports; no session);
(d) the command's CPU time (user + system, ``time.process_time``) from the interpreter's
    start to its first put, in a process that runs `clnet stop`'s own ``main`` and exits at
    that put: what the command costs on a quiet machine, and a figure that the other
    processes of a loaded one inflate much less than a wall time. ``--cpu-only``: just this.

Agents exit after a stop, so every repetition starts new ones (not timed). Prints the median
and the largest of each, and the per-motor spread of (b).
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

if not os.environ.get("PYTHONPATH"):  # an A/B run names the tree it measures by PYTHONPATH
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edge_agent import protocol as p  # noqa: E402
from edge_agent.actuators.pty_device import PtyMotor  # noqa: E402

RUN_PREFIX = "estop"


def start_router() -> tuple[subprocess.Popen, str]:
    router = subprocess.Popen([sys.executable, "-m", "supervisor.runtime.router", "--listen", "tcp/127.0.0.1:0"],
                              stdout=subprocess.PIPE, text=True)
    line = router.stdout.readline()  # "clnet-router listening on tcp/127.0.0.1:PORT"
    return router, line.split()[-1]


class StalledRun:
    """Agents of one run, each in its own process, each waiting in a stalled MOVE."""

    def __init__(self, endpoint: str, run: str, n_edges: int, state_dir: Path) -> None:
        import zenoh

        from edge_agent.bus.zenoh_config import zenoh_config
        self.run, self.endpoint = run, endpoint
        self.motors = {str(e): PtyMotor(14.0, stall_after=0) for e in range(n_edges)}
        self.agents = [subprocess.Popen(
            [sys.executable, "-m", "edge_agent", "--run", run, "--edge", edge, "--connect", endpoint,
             "--state-dir", str(state_dir), "--log-level", "WARNING", "--actuator", "serial",
             "--actuator-option", f"port={motor.port}", "--actuator-option", "configure=read",
             "--actuator-option", "move_timeout=600"], stderr=subprocess.DEVNULL)
            for edge, motor in self.motors.items()]
        self.session = zenoh.open(zenoh_config(connect=[endpoint]))

    def stall(self, timeout: float = 60.0) -> None:
        """Configure and free every edge (queries: each answered), then the clamped lengths
        as puts; return when every motor is running a MOVE it will not finish."""
        for edge in self.motors:
            self._ask(p.configure_key(self.run, edge), p.Configure(
                run=self.run, step=0, edge=edge, alpha=0.5, L=14.0, L_min=12.0, L_max=16.0, quantum=0.0), timeout)
            self._ask(p.free_key(self.run, edge), p.FreeLength(run=self.run, step=1, task="t", edge=edge, s=20.0),
                      timeout)
            self.session.put(p.clamped_key(self.run, edge),
                             p.ClampedLength(run=self.run, step=1, task="t", edge=edge, s=20.4).to_wire())
        for edge, motor in self.motors.items():
            if not motor.moving.wait(timeout):
                raise RuntimeError(f"edge {edge}: no MOVE within {timeout} s ({motor.commands})")

    def _ask(self, key: str, message: p.Message, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:  # the agent may not serve its keys yet
            for reply in self.session.get(key, payload=message.to_wire(), timeout=2.0):
                if reply.ok is not None:
                    return
        raise RuntimeError(f"no answer on {key} within {timeout} s")

    def stopped_at(self, timeout: float = 30.0) -> list[float]:
        """When each motor received STOP (monotonic seconds)."""
        deadline = time.monotonic() + timeout
        out = []
        for edge, motor in self.motors.items():
            while "STOP" not in motor.commands:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"edge {edge}: no STOP within {timeout} s ({motor.commands})")
                time.sleep(0.001)  # polling the fake device's log: the measurement uses its timestamps
            out.append(motor.received[motor.commands.index("STOP")])
        return out

    def close(self) -> None:
        for agent in self.agents:
            try:
                agent.wait(30)
            except subprocess.TimeoutExpired:
                agent.kill()
                agent.wait()
        self.session.close()
        for motor in self.motors.values():
            motor.close()


def one(endpoint: str, n_edges: int, k: int, how: str, state_dir: Path) -> list[float]:
    """One repetition: seconds from the stop to each motor's STOP."""
    stalled = StalledRun(endpoint, f"{RUN_PREFIX}{os.getpid()}-{how}{k}", n_edges, state_dir)
    try:
        stalled.stall()
        if how == "command":
            started = time.monotonic()
            cli = subprocess.Popen([sys.executable, "-m", "supervisor.cli", "stop", stalled.run, "--connect",
                                    endpoint, "--wait", "0"], stderr=subprocess.DEVNULL)
        else:
            from supervisor.cli.cmd_stop import publish_stop
            started = time.monotonic()
            publish_stop(stalled.session, stalled.run, 1, "bench")
        at = stalled.stopped_at()
        if how == "command":
            cli.wait(30)
        return [t - started for t in at]
    finally:
        stalled.close()


def startup_s() -> float:
    started = time.monotonic()
    subprocess.run([sys.executable, "-m", "supervisor.cli", "stop", "--help"], stdout=subprocess.DEVNULL, check=True)
    return time.monotonic() - started


# runs `clnet stop RUN --connect ENDPOINT --wait 0` and prints its CPU ms at the first put
_CPU_TO_PUT = """
import os, sys, time
from supervisor.cli import main
import supervisor.cli.cmd_stop as cmd
put = cmd.publish_stop
def at_the_put(*args, **kwargs):
    put(*args, **kwargs)
    print(f"{time.process_time() * 1e3:.2f}", flush=True)
    os._exit(0)
cmd.publish_stop = at_the_put
main(["stop", "cpu-probe", "--connect", sys.argv[1], "--wait", "0"])
"""


def cpu_to_put_ms(endpoint: str) -> float:
    out = subprocess.run([sys.executable, "-c", _CPU_TO_PUT, endpoint], capture_output=True, text=True, check=True)
    return float(out.stdout.split()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--edges", type=int, default=5, help="agent processes, one stalled motor each (default 5)")
    parser.add_argument("--repeats", type=int, default=7, help="repetitions of each way (default 7)")
    parser.add_argument("--cpu-only", action="store_true", help="only (d): the command's CPU time to its first put")
    args = parser.parse_args(argv)
    import tempfile
    router, endpoint = start_router()
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}; {args.edges} agent processes on stalled pty motors; "
          f"load average {os.getloadavg()[0]:.1f}")
    try:
        cpu = [cpu_to_put_ms(endpoint) for _ in range(args.repeats)]
        print(f"cpu     : clnet stop, CPU from start to its first put median {statistics.median(cpu):7.1f} ms, "
              f"min {min(cpu):7.1f} ms, max {max(cpu):7.1f} ms (median of {args.repeats})", flush=True)
        if args.cpu_only:
            return 0
        with tempfile.TemporaryDirectory() as state:
            for how in ("command", "message"):
                runs = [one(endpoint, args.edges, k, how, Path(state)) for k in range(args.repeats)]
                last = [max(r) * 1e3 for r in runs]
                spread = [(max(r) - min(r)) * 1e3 for r in runs]
                print(f"{how:8s}: to the last motor's STOP median {statistics.median(last):7.1f} ms, max "
                      f"{max(last):7.1f} ms; first-to-last motor {statistics.median(spread):5.1f} ms "
                      f"(median of {args.repeats})", flush=True)
        help_ms = [startup_s() * 1e3 for _ in range(args.repeats)]
        print(f"start-up: clnet stop --help, spawn to exit median {statistics.median(help_ms):7.1f} ms, max "
              f"{max(help_ms):7.1f} ms; load average {os.getloadavg()[0]:.1f}", flush=True)
    finally:
        router.terminate()
        router.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
