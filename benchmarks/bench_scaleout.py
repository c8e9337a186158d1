"""A rehearsal beyond one host: network namespaces as hosts, a Zenoh router on each, meshed
(docs/SCALE-OUT.md, BENCHMARKS.md "Scale-out (eight namespaces)").

    sudo python benchmarks/bench_scaleout.py                       # 8 hosts, random --size 10000
    sudo python benchmarks/bench_scaleout.py --size 1000 --hosts 4 --steps 6   # quick

The hosts are namespaces ``clso<pid>h<i>``, each with one veth into a switch namespace
``clso<pid>sw`` (a Linux bridge), address 10.211.0.<i+1>/24 and no route anywhere else: a
process inside can reach its own loopback and the other hosts, nothing more. Host i runs a
router listening on its own 127.0.0.1 and LAN address, connected to every router j < i (a
full mesh, ``--topology star``: to host 0 only); every component connects to its own host's
router on 127.0.0.1. Host 0 also runs the physics server, the supervisor and a passive
observer; the tunable edges are split over the hosts in the order of their ids as strings (as the launcher groups them), ``--agents-per-host``
batched agent processes on each.

Reported: step time (gaps between consecutive step records, as the supervisor stamps them)
against the in-process run of the same scene measured afterwards in this process; messages
and payload bytes per step as the observer sees them (subscribers on the keys the data
moves on, which no component's behaviour depends on; queries, i.e. the relax requests on
host 0, are not visible to a subscriber and are counted from the supervisor's summary);
bytes and packets on the wire between hosts (the veths' counters, read through
/proc/<router pid>/net/dev, so TCP/IP and Zenoh framing included); CPU a step by
component (physics server, supervisor, agents, routers: /proc/<pid>/stat between the
second step row and the last) and its sum over the cores, the least wall a step can take
on this machine, beside the in-process run's CPU a step; the learned L against the
in-process L (max |diff|, must be 0). Access control off: see docs/SCALE-OUT.md.

Everything it creates is removed at the end, on failure and on Ctrl-C (try/finally, atexit,
SIGTERM): processes by their pid (each leads its own process group), namespaces by name.
"""
from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Optional, Sequence

if TYPE_CHECKING:
    from supervisor.security.policy import RunPolicy

SUBNET = "10.211.0"  # inside the namespaces this script creates; no route leads there from elsewhere
PORT = 7447
LOCAL = f"tcp/127.0.0.1:{PORT}"  # each namespace's own loopback
LAN_IF = "lan0"
OBSERVED = ("group/*/batch", "group/*/reply", "edge/*/configure", "edge/*/free", "edge/*/clamped",
            "edge/*/reply", "control")  # never edge/*/state: a listener there makes agents publish it


# ------------------------------------------------------------------ the hosts
def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@dataclass
class Lan:
    """``hosts`` namespaces on one bridge in a switch namespace; nothing in the root namespace."""

    hosts: int
    cores: tuple = ()   # pinned (taskset): host 0 on the first, every other host on the second
    tag: str = field(default_factory=lambda: f"clso{os.getpid()}")
    made: list[str] = field(default_factory=list)

    def name(self, i: int) -> str:
        return f"{self.tag}h{i}"

    @property
    def switch(self) -> str:
        return f"{self.tag}sw"

    @staticmethod
    def addr(i: int) -> str:
        return f"{SUBNET}.{i + 1}"

    def exec_prefix(self, i: int) -> list[str]:
        """``ip netns exec`` execs the command (and ``taskset``, when pinned): the pid the
        launcher keeps is the component's."""
        pinned = ["taskset", "-c", str(self.cores[0] if i == 0 else self.cores[1])] if self.cores else []
        return ["ip", "netns", "exec", self.name(i), *pinned]

    def create(self) -> None:
        for ns in [self.switch] + [self.name(i) for i in range(self.hosts)]:
            ip("netns", "add", ns)
            self.made.append(ns)
        ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        ip("-n", self.switch, "link", "set", "br0", "up")
        for i in range(self.hosts):
            host = self.name(i)
            ip("link", "add", LAN_IF, "netns", host, "type", "veth", "peer", "name", f"p{i}", "netns", self.switch)
            ip("-n", self.switch, "link", "set", f"p{i}", "master", "br0", "up")
            ip("-n", host, "addr", "add", f"{self.addr(i)}/24", "dev", LAN_IF)
            ip("-n", host, "link", "set", LAN_IF, "up")
            ip("-n", host, "link", "set", "lo", "up")

    def destroy(self) -> None:
        """Delete every namespace made (their veths and the bridge go with them); idempotent."""
        while self.made:
            subprocess.run(["ip", "netns", "del", self.made.pop()], capture_output=True)


@dataclass
class MeshSecurity:
    """Access control on every router: the run's policy (supervisor/security) with the
    routers as peers, mutual TLS between them, usrpwd for each host's own components."""

    policy: "RunPolicy"
    tls: dict
    users: Path

    @staticmethod
    def router_name(i: int) -> str:
        return f"router-{i}"

    @classmethod
    def make(cls, run: str, edges: Sequence[str], groups: Sequence[Sequence[str]], hosts: int,
             directory: Path) -> "MeshSecurity":
        from supervisor.security.files import private_dir, write_mesh_tls, write_users
        from supervisor.security.policy import make_policy
        policy = make_policy(run)
        policy.add_agents(edges, [g for g in groups if len(g) > 1], alone=False)
        policy.peer_routers = tuple(cls.router_name(i) for i in range(hosts))
        directory = private_dir(directory)
        tls = write_mesh_tls(directory, {cls.router_name(i): [Lan.addr(i)] for i in range(hosts)})
        return cls(policy, tls, write_users(directory, policy))

    def router(self, i: int) -> dict:
        """What router i's configuration adds: its credentials, its certificate, the ACL."""
        name = self.router_name(i)
        tls = {"root_ca_certificate": str(self.tls["ca"]), "enable_mtls": True,
               "listen_private_key": str(self.tls[f"{name}-key"]), "listen_certificate": str(self.tls[f"{name}-cert"]),
               "connect_private_key": str(self.tls[f"{name}-key"]), "connect_certificate": str(self.tls[f"{name}-cert"])}
        policy = self.policy
        return {"auth": {"usrpwd": {"user": policy.router_user, "password": policy.router_password,
                                    "dictionary_file": str(self.users)}},
                "link": {"tls": tls}, "access_control": policy.access_control()}


def router_config(i: int, hosts: int, topology: str, security: Optional[MeshSecurity] = None) -> dict:
    peers = range(i) if topology == "mesh" else ([0] if i else [])
    lan = "tls" if security is not None else "tcp"  # routers authenticate each other by certificate
    conf = {"mode": "router",
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},  # links as configured only
            # the namespaces share /dev/shm: with shared memory on, Zenoh would hand payloads
            # of more than a few kB between the routers through it, not over the LAN
            "transport": {"shared_memory": {"enabled": False}},
            "listen": {"endpoints": [LOCAL, f"{lan}/{Lan.addr(i)}:{PORT}"]},
            "connect": {"endpoints": [f"{lan}/{Lan.addr(j)}:{PORT}" for j in peers]}}
    if security is not None:
        extra = security.router(i)
        conf["access_control"] = extra.pop("access_control")
        conf["transport"].update(extra)
    return conf


def links_of(lan: Lan, i: int) -> int:
    """Established router-to-router TCP links of host i (to other hosts' port)."""
    out = subprocess.run(["ip", "netns", "exec", lan.name(i), "ss", "-Htn", "state", "established"],
                         check=True, capture_output=True, text=True).stdout
    return sum(1 for line in out.splitlines() if f"{SUBNET}." in line)


def wire_counters(router_pids: Sequence[int]) -> tuple[int, int]:
    """Bytes and packets sent on every host's LAN veth (each inter-host packet once)."""
    tx_bytes = tx_packets = 0
    for pid in router_pids:
        for line in Path(f"/proc/{pid}/net/dev").read_text().splitlines():
            name, _, rest = line.partition(":")
            if name.strip() == LAN_IF:
                cols = rest.split()
                tx_bytes, tx_packets = tx_bytes + int(cols[8]), tx_packets + int(cols[9])
    return tx_bytes, tx_packets


# ------------------------------------------------------------------ the passive observer
def header(payload: bytes) -> tuple[str, int]:
    """(kind, step) from the header fields, which the reference encoder writes first."""
    import msgpack
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(payload)
    got: dict = {}
    for _ in range(unpacker.read_map_header()):
        key = unpacker.unpack()
        if key in ("kind", "step"):
            got[key] = unpacker.unpack()
            if len(got) == 2:
                break
        else:
            unpacker.skip()
    return str(got.get("kind")), int(got.get("step", -1))


def forge(run: str, config: str, seconds: Optional[float] = None) -> int:
    """A compromised agent process: with its group's credentials, put halts on the run's
    control key (the supervisor's right alone) every 0.1 s; its router must drop them all.
    It goes on until stopped (``seconds`` None): started before the supervisor, a forger
    that stopped early could halt the physics server and agents before the supervisor hears
    the control key, which then waits out its timeout (the control case's race)."""
    import zenoh

    from edge_agent import protocol as p
    with zenoh.open(zenoh.Config.from_file(config)) as session:
        print("forger ready", flush=True)
        halt = p.Halt(run=run, step=1, reason="forged by an agent").to_wire()
        deadline = math.inf if seconds is None else time.monotonic() + seconds
        while time.monotonic() < deadline:
            session.put(p.control_key(run), halt)
            time.sleep(0.1)
    return 0


def observe(run: str, out: str, config: Optional[str] = None) -> int:
    """Count every message on OBSERVED keys by step and channel until the run's halt."""
    import zenoh

    from edge_agent.bus.zenoh_config import zenoh_config
    counts: dict[int, dict[str, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    lock, halted = threading.Lock(), threading.Event()

    def on_sample(sample) -> None:
        payload = sample.payload.to_bytes()
        parts = str(sample.key_expr).split("/")  # clnet/<run>/group/<g>/batch -> group/batch
        channel = f"{parts[2]}/{parts[-1]}" if len(parts) > 3 else parts[2]
        kind, step = header(payload)
        with lock:
            cell = counts[step][channel]
            cell[0] += 1
            cell[1] += len(payload)
        if kind == "halt":
            halted.set()

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    conf = zenoh.Config.from_file(config) if config else zenoh_config(connect=[LOCAL])
    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber(f"clnet/{run}/{k}", on_sample) for k in OBSERVED]
        print("observer ready", flush=True)
        while not (halted.is_set() or stop.is_set()):
            halted.wait(0.2)
        time.sleep(0.5)  # late replies of the last step
        for sub in subs:
            sub.undeclare()
    with lock:
        Path(out).write_text(json.dumps({str(s): dict(c) for s, c in counts.items()}))
    return 0


# ------------------------------------------------------------------ the rehearsal
@dataclass
class Children:
    """Processes this script started itself (the observer), stopped by pid."""

    procs: list[subprocess.Popen] = field(default_factory=list)

    def start(self, argv: Sequence[str], **kw) -> subprocess.Popen:
        proc = subprocess.Popen(list(argv), start_new_session=True, **kw)
        self.procs.append(proc)
        return proc

    def stop(self) -> None:
        while self.procs:
            proc = self.procs.pop()
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(3)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()


def split(edges: Sequence[str], parts: int) -> list[list[str]]:
    """``edges`` in order, in ``parts`` contiguous runs of nearly equal length."""
    bounds = [round(k * len(edges) / parts) for k in range(parts + 1)]
    return [list(edges[a:b]) for a, b in zip(bounds, bounds[1:])]


def cpu_seconds(pids: Sequence[int]) -> float:
    """User plus system CPU time of ``pids`` (all their threads), from /proc/<pid>/stat; a
    process gone counts 0 (clock ticks: 10 ms resolution, so only differences over many
    steps mean anything)."""
    tick, total = os.sysconf("SC_CLK_TCK"), 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        total += int(fields[11]) + int(fields[12])   # utime, stime: fields 14 and 15 of stat(5)
    return total / tick


def _cpu_per_step(marks: list[tuple[int, dict[str, float]]]) -> dict:
    """CPU seconds a step by role, from the second row to the last one seen (the first row
    holds the configure round and calibration, as for the wire counters)."""
    if len(marks) < 3:
        return {}
    (r0, c0), (r1, c1) = marks[1], marks[-1]
    return {role: (c1[role] - c0[role]) / (r1 - r0) for role in c0} if r1 > r0 else {}


class StepWatch(threading.Thread):
    """Wire counters at each new row of steps.jsonl (polled: no component is changed)."""

    def __init__(self, path: Path, router_pids: Sequence[int], roles: Optional[dict[str, list[int]]] = None):
        super().__init__(daemon=True)
        self.path, self.router_pids = path, list(router_pids)
        self.roles = roles or {}   # role -> pids whose CPU time is read at each row
        self.marks: list[tuple[int, int, int]] = []  # (rows, tx bytes, tx packets)
        self.cpu_marks: list[tuple[int, dict[str, float]]] = []  # (rows, role -> CPU seconds)
        self.done = threading.Event()
        self.first_row_at: Optional[float] = None

    def run(self) -> None:
        rows, offset = 0, 0
        while not self.done.is_set():
            # only what was appended since the last look (a row at 10^4 edges is ~0.5 MB:
            # reading the whole file every 2 ms took a core from the run it measures)
            try:
                size = os.stat(self.path).st_size
            except FileNotFoundError:
                size = 0
            if size > offset:
                with open(self.path, "rb") as f:
                    f.seek(offset)
                    now = rows + f.read(size - offset).count(b"\n")
                offset = size
                if now != rows:
                    rows = now
                    self.first_row_at = self.first_row_at or time.perf_counter()
                    self.marks.append((rows, *wire_counters(self.router_pids)))
                    self.cpu_marks.append((rows, {r: cpu_seconds(p) for r, p in self.roles.items()}))
            self.done.wait(0.002)


def rehearse(hosts: int = 8, size: int = 10000, steps: int = 6, agents_per_host: int = 1,
             topology: str = "mesh", seed: Optional[int] = None, work: Optional[Path] = None,
             log_level: str = "WARNING", note=lambda text: None, deadline_s: float = 3600.0,
             secure: bool = False, forge_halts: bool = False, forge_as: Optional[str] = None,
             observe: bool = True, error_threshold: Optional[float] = None, pin: bool = False) -> dict:
    """Set up ``hosts`` namespaces, train over them, tear everything down; the figures.
    ``secure``: access control on every router (``MeshSecurity``); ``forge_halts``: and a
    process on host 1 with its agents' credentials (or role ``forge_as``'s) puts halts
    while the run goes on. ``error_threshold``: the halting rule's, both paths (1e-30: run
    on to the step limit, for steadier figures). ``pin``: host 0 (physics server,
    supervisor, its router) alone on one core, the other hosts on another, and the
    in-process peer on host 0's: host 0 as a machine of its own, as on real hosts."""
    from physics_server.scenes import load_scene
    from supervisor.runtime.launcher import Stack

    run = f"so{os.getpid()}"
    keep = work is not None
    work = Path(work or tempfile.mkdtemp(prefix="clnet-scaleout-"))
    edges = [str(int(e)) for e in load_scene("random", size=size, seed=seed).tunable]
    affinity = os.sched_getaffinity(0)
    cores = tuple(sorted(affinity)[:2]) if pin else ()
    lan, children = Lan(hosts, cores), Children()
    stacks = [Stack(run, work / f"host{i}", log_level=log_level) for i in range(hosts)]
    # hosts and their processes take ranges of ids in string order, as the launcher's groups
    # (launcher.chunks): each group's access-control rules then name a few prefixes (policy.key_cover)
    groups = [split(part, agents_per_host) for part in split(sorted(edges), hosts)]
    security = MeshSecurity.make(run, edges, sum(groups, []), hosts, work / "security") if secure else None
    cleanup = _cleanup_once(stacks, children, lan)
    atexit.register(cleanup)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        lan.create()
        t0 = time.perf_counter()
        for i, stack in enumerate(stacks):  # in order: router i connects to routers already up
            conf = stack.work_dir / "router.json5"
            conf.write_text(json.dumps(router_config(i, hosts, topology, security)))
            stack.start_router(config=str(conf), wrapper=lan.exec_prefix(i))
            stack.set_endpoint(LOCAL)
            if security is not None:  # every component with its own user, from the one policy
                stack.policy = security.policy
        links = _wait_links(lan, hosts, topology)
        note(f"{hosts} routers up, {sum(links) // 2} links ({topology}) in {time.perf_counter() - t0:.1f} s")
        stacks[0].start_physics("random", size, seed, wrapper=lan.exec_prefix(0))
        t_agents = time.perf_counter()
        for i, part in enumerate(groups):
            for group in part:
                stacks[i].start_agent(group, wrapper=lan.exec_prefix(i))
        observed = work / "observed.json"
        as_observer = ["--observe-config", stacks[0].role_config("observer")] if security is not None else []
        obs = None
        if observe:  # it is delivered every batch and reply too: its cost is in the bus step
            obs = children.start([*lan.exec_prefix(0), sys.executable, os.path.abspath(__file__), "--observe", run,
                                  "--observe-out", str(observed), *as_observer], stdout=subprocess.PIPE)
            if obs.stdout.readline().strip() != b"observer ready":
                raise RuntimeError("the observer did not start")
        if forge_halts:
            forger = children.start([*lan.exec_prefix(1), sys.executable, os.path.abspath(__file__), "--forge", run,
                                     "--forge-config", str(_forger_config(stacks[1], security, groups[1][0], forge_as))],
                                    stdout=subprocess.PIPE)
            if forger.stdout.readline().strip() != b"forger ready":
                raise RuntimeError("the forger did not start")
        out_dir = work / f"record-{run}"  # a kept --work may hold an earlier run's
        argv = ["random", "--size", str(size), "--steps", str(steps), "--json", "--timeout", "600",
                "--start-timeout", "3600", "--out", str(out_dir)] + (["--seed", str(seed)] if seed is not None else [])
        argv += ["--error-threshold", repr(error_threshold)] if error_threshold is not None else []
        router_pids = [s.procs["router"].pid for s in stacks]
        wire0 = wire_counters(router_pids)
        t_sup = time.perf_counter()
        sup = stacks[0].start_supervisor(argv, stdout=subprocess.PIPE, wrapper=lan.exec_prefix(0))
        roles = {"physics server": [stacks[0].procs["physics"].pid], "supervisor": [sup.pid],
                 "agents": [p.pid for s in stacks for n, p in s.procs.items()
                            if n not in ("router", "physics", "supervisor")],
                 "routers": router_pids}
        watch = StepWatch(out_dir / "steps.jsonl", router_pids, roles)
        watch.start()
        out = _supervise(sup, stacks, deadline_s)
        bus_wall = time.perf_counter() - t_sup
        watch.done.set()
        if sup.returncode != 0:
            raise RuntimeError(f"supervisor exit {sup.returncode}: {stacks[0].log('supervisor')[-2000:]}")
        summary = json.loads(out.decode().strip().splitlines()[-1])
        if obs is not None:
            obs.wait(30)
        counted = json.loads(observed.read_text()) if obs is not None else {}
        wire_total = wire_counters(watch.router_pids)
        figures = {"hosts": hosts, "topology": topology, "links": sum(links) // 2, "edges": len(edges),
                   "agent_processes": hosts * agents_per_host, "steps": summary["steps"],
                   "bus_step_s": summary["bus"]["step_s"], "physics_calls": summary["bus"]["physics_calls"],
                   "bus_wall_s": bus_wall, "roster_s": summary.get("startup_s"),
                   "agents_to_first_step_s": watch.first_row_at - t_agents if watch.first_row_at else None, "wire_all_run": [b - a for a, b in zip(wire0, wire_total)],
                   "wire_per_step": _per_step(watch.marks), "observed": _observed_per_step(counted),
                   "cpu_per_step_s": _cpu_per_step(watch.cpu_marks),
                   "halts_observed": sum(c.get("control", [0, 0])[0] for c in counted.values()),
                   "L_bus": summary["L_final"]}
    finally:
        cleanup()
        signal.signal(signal.SIGTERM, previous)
        if not keep:  # logs, records and 10^4 agents' state files, unless --work asked for them
            shutil.rmtree(work, ignore_errors=True)
    if pin:
        os.sched_setaffinity(0, {cores[0]})
    try:
        figures.update(_inproc(size, seed, steps, figures.pop("L_bus"), error_threshold))
    finally:
        os.sched_setaffinity(0, affinity)
    figures["secure"], figures["forged_halts"] = secure, forge_halts
    return figures


def _forger_config(stack, security: Optional[MeshSecurity], edges: Sequence[str], role: Optional[str]) -> Path:
    """Host 1's agents' own credentials, or ``role``'s (another Zenoh id, so the real process
    is not displaced), connecting to host 1's router as they do."""
    if security is None:
        raise ValueError("forging needs the secured rehearsal (--secure): without access control a halt is a halt")
    role = role or security.policy.agent_role(edges).user
    conf = security.policy.client_config(role, [LOCAL])
    conf.pop("id", None)
    from supervisor.security.files import private_dir, write_json
    return write_json(private_dir(stack.security_dir) / "forger.json5", conf)


def _supervise(sup: subprocess.Popen, stacks, deadline_s: float) -> bytes:
    """The supervisor's stdout once it exits; fails at once if another component died first
    (a supervisor waiting for a dead physics server would wait out its start timeout)."""
    box: list[bytes] = []
    reader = threading.Thread(target=lambda: box.append(sup.stdout.read()), daemon=True)
    reader.start()
    deadline = time.monotonic() + deadline_s
    while sup.poll() is None:
        for i, stack in enumerate(stacks):
            for name, proc in stack.procs.items():
                if name != "supervisor" and proc.poll() not in (None, 0):
                    raise RuntimeError(f"host {i}: {name} exited {proc.returncode}: {stack.log(name)[-1500:]}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the run did not end within {deadline_s:g} s")
        time.sleep(0.2)
    reader.join(30)
    return box[0] if box else b""


def _cleanup_once(stacks, children: Children, lan: Lan):
    def cleanup() -> None:
        children.stop()
        _terminate_all(stacks)
        for stack in reversed(stacks):  # reaps; SIGKILL for what outlived the grace period
            stack.close()
        lan.destroy()
    return cleanup


def _terminate_all(stacks, grace_s: float = 5.0) -> None:
    """SIGTERM to every component at once, by pid, then one shared grace period (one stack
    after another, 3 s each, took a minute at 10^4 edges)."""
    procs = [proc for stack in stacks for proc in stack.procs.values() if proc.poll() is None]
    for proc in procs:
        try:
            os.killpg(proc.pid, signal.SIGTERM)  # each component leads its own process group
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace_s
    for proc in procs:
        try:
            proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass


def _wait_links(lan: Lan, hosts: int, topology: str, timeout: float = 30.0) -> list[int]:
    want = [hosts - 1] * hosts if topology == "mesh" else [hosts - 1] + [1] * (hosts - 1)
    deadline = time.monotonic() + timeout
    while True:
        links = [links_of(lan, i) for i in range(hosts)]
        if links == want or time.monotonic() > deadline:
            if links != want:
                raise RuntimeError(f"router links per host {links}, expected {want}")
            return links
        time.sleep(0.1)


def _per_step(marks: list[tuple[int, int, int]]) -> dict:
    """Wire bytes/packets between consecutive step rows (the first row's own step is skipped:
    it holds the configure round and calibration)."""
    gaps = [(b[1] - a[1], b[2] - a[2]) for a, b in zip(marks, marks[1:])]
    if not gaps:
        return {"bytes": float("nan"), "packets": float("nan")}
    return {"bytes": statistics.mean(g[0] for g in gaps), "packets": statistics.mean(g[1] for g in gaps)}


def _observed_per_step(counted: dict) -> dict:
    """Messages and payload bytes per learning step (steps >= 2, like the step times), by channel."""
    steps = [s for s in counted if int(s) >= 2]
    channels = sorted({c for s in steps for c in counted[s]} - {"control"})  # the halt: once a run
    per = {c: [sum(counted[s].get(c, [0, 0])[0] for s in steps) / max(1, len(steps)),
               sum(counted[s].get(c, [0, 0])[1] for s in steps) / max(1, len(steps))] for c in channels}
    return {"steps": len(steps), "by_channel": per,
            "messages": sum(v[0] for v in per.values()), "bytes": sum(v[1] for v in per.values())}


def _inproc(size: int, seed: Optional[int], steps: int, L_bus: Sequence[float],
            error_threshold: Optional[float] = None) -> dict:
    """The same training in process (the reference): its step times and the L diff."""
    from supervisor.cli import cmd_train
    from edge_agent.bus import gc_tuning
    from supervisor.runtime.inproc import run_configs
    args = argparse.Namespace(scene="random", task=None, alpha=None, eta=None, steps=steps, seed=seed,
                              variant=None, noise=None, no_quantize=False, error_threshold=error_threshold,
                              trials=False, solver="auto", ftol=None, size=size)
    from supervisor.runtime.record import RunRecord
    scene, L, configs, tasks = cmd_train.prepare(args)
    stamps: list[float] = []
    cpu: list[float] = []   # this process's CPU time at each step (the in-process run is all of it)
    with tempfile.TemporaryDirectory(prefix="clnet-scaleout-inproc-") as tmp:
        record = RunRecord(Path(tmp) / "record")  # as the bus run's supervisor (--out) and `clnet train` write one

        def on_step(rec) -> None:  # stamped, then written, as the supervisor does
            stamps.append(time.perf_counter())
            cpu.append(time.process_time())
            record.write_step(rec.as_dict())
        gc_tuning.tune()   # as `clnet train` runs it (and every bus component)
        results = run_configs(scene, configs, L, on_step, tasks=tasks)
        record.close()
    L_in = cmd_train.summarise(scene.name, results, False)["L_final"]
    diff = max(abs(a - b) for a, b in zip(L_in, L_bus)) if len(L_in) == len(L_bus) else float("inf")
    return {"inproc_step_s": [b - a for a, b in zip(stamps, stamps[1:])], "max_abs_L_diff": diff,
            "inproc_cpu_per_step_s": (cpu[-1] - cpu[1]) / (len(cpu) - 2) if len(cpu) > 2 else float("nan"),
            "L_equal": len(L_in) == len(L_bus) and all(a == b for a, b in zip(L_in, L_bus))}


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


# ------------------------------------------------------------------ report
def _cpu_line(f: dict) -> str:
    """CPU a step by role, their sum, and that sum over the cores: the least wall a step can
    take here however well the processes overlap."""
    cpu = f.get("cpu_per_step_s") or {}
    if not cpu:
        return "CPU per step: too few steps recorded"
    total, cores = sum(cpu.values()), len(os.sched_getaffinity(0))
    parts = ", ".join(f"{role} {1e3 * v:.1f}" for role, v in cpu.items())
    return (f"CPU per step, ms: {parts}; all {1e3 * total:.1f}, over {cores} cores at least "
            f"{1e3 * total / cores:.1f} ms of wall; in process {1e3 * f['inproc_cpu_per_step_s']:.1f}")


def report(f: dict) -> str:
    bus, inp = f["bus_step_s"], f["inproc_step_s"]
    ms = lambda xs, fn: 1e3 * fn(xs) if xs else float("nan")  # noqa: E731
    obs, wire = f["observed"], f["wire_per_step"]
    lines = [
        f"{f['hosts']} hosts ({f['topology']}, {f['links']} router links), {f['edges']} edges in "
        f"{f['agent_processes']} agent processes, {f['steps']} steps; load {f['load']}",
        "",
        "| figure | bus (namespaces) | in process | ratio |",
        "|---|---|---|---|",
        f"| step, mean ms | {ms(bus, statistics.mean):.1f} | {ms(inp, statistics.mean):.1f} | "
        f"{statistics.mean(bus) / statistics.mean(inp):.2f}x |",
        f"| step, median ms | {ms(bus, statistics.median):.1f} | {ms(inp, statistics.median):.1f} | "
        f"{statistics.median(bus) / statistics.median(inp):.2f}x |",
        "",
        f"messages per step (observer, steps 2..{f['steps']}): {obs['messages']:.1f}, payload "
        f"{obs['bytes'] / 1e3:.1f} kB; by channel: " + ", ".join(
            f"{c} {v[0]:.1f} msgs / {v[1] / 1e3:.1f} kB" for c, v in obs["by_channel"].items()),
        f"queries (relax and physics calls on host 0, whole run): {f['physics_calls']}",
        f"wire between hosts per step: {wire['bytes'] / 1e3:.1f} kB in {wire['packets']:.0f} packets; "
        f"whole run {f['wire_all_run'][0] / 1e6:.2f} MB in {f['wire_all_run'][1]} packets",
        f"bus run wall (supervisor start to exit): {f['bus_wall_s']:.1f} s; roster complete after "
        f"{f['roster_s']:.1f} s (the supervisor's start-up); agents started to step 1 recorded: "
        f"{f['agents_to_first_step_s']:.1f} s",
        _cpu_line(f),
        f"learned L against in process: max |diff| = {f['max_abs_L_diff']:.3g}, "
        f"{'equal to the last bit' if f['L_equal'] else 'NOT EQUAL'}",
    ]
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hosts", type=int, default=8)
    parser.add_argument("--size", type=int, default=10000, help="random scene size (as `clnet scene export random`)")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--agents-per-host", type=int, default=1, help="batched agent processes per host")
    parser.add_argument("--topology", choices=("mesh", "star"), default="mesh")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--work", type=Path, default=None, help="keep logs and the record here")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--secure", action="store_true",
                        help="access control on every router, mutual TLS between them (MeshSecurity)")
    parser.add_argument("--forge-halts", action="store_true",
                        help="with --secure: a process on host 1 with its agents' credentials puts halts meanwhile")
    parser.add_argument("--no-observer", action="store_true",
                        help="no passive observer on host 0 (no message counts; it is delivered every batch)")
    parser.add_argument("--error-threshold", type=float, default=None,
                        help="the halting rule's error threshold, both paths (e.g. 1e-30: run to --steps)")
    parser.add_argument("--pin", action="store_true",
                        help="host 0 alone on one core (and the in-process peer), the other hosts on another")
    parser.add_argument("--observe", help=argparse.SUPPRESS)
    parser.add_argument("--observe-out", help=argparse.SUPPRESS)
    parser.add_argument("--observe-config", help=argparse.SUPPRESS)
    parser.add_argument("--forge", help=argparse.SUPPRESS)
    parser.add_argument("--forge-config", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.observe:
        return observe(args.observe, args.observe_out, args.observe_config)
    if args.forge:
        return forge(args.forge, args.forge_config)
    if os.geteuid() != 0 or shutil.which("ip") is None:
        print("bench_scaleout: needs root and `ip netns`", file=sys.stderr)
        return 2
    if not 2 <= args.hosts <= 200 or args.agents_per_host < 1 or args.steps < 3:
        parser.error("--hosts 2..200, --agents-per-host >= 1, --steps >= 3")
    if args.pin and len(os.sched_getaffinity(0)) < 2:
        parser.error("--pin needs two cores")
    if args.forge_halts and not args.secure:
        parser.error("--forge-halts needs --secure (without access control a forged halt ends the run)")
    load0 = os.getloadavg()
    figures = rehearse(args.hosts, args.size, args.steps, args.agents_per_host, args.topology, args.seed,
                       args.work, note=lambda t: print(f"bench_scaleout: {t}", file=sys.stderr, flush=True),
                       secure=args.secure, forge_halts=args.forge_halts, observe=not args.no_observer,
                       error_threshold=args.error_threshold, pin=args.pin)
    figures["load"] = f"{load0[0]:.1f} at start, {os.getloadavg()[0]:.1f} at end (1-min average, {os.cpu_count()} cores)"
    print(json.dumps(figures, indent=1) if args.json else report(figures))
    return 0 if figures["L_equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
