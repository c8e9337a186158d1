"""Chaos benchmark: bus trainings with random faults injected mid-run (BENCHMARKS.md, "Chaos").

    python benchmarks/bench_chaos.py [--runs 20] [--seed 0] [--json]

Each run is a bus training (`symmetry-sim` and `nonlinear-39` in turn) on the **secured
default**: a Zenoh router with the run's access control and passwords (launcher.Stack,
``secure()``), every component its own process with its own user. While it runs, faults
drawn from a seeded RNG land at chosen steps (as soon as the first agent's reply of the
planned phase of that step is heard):

- ``agent``: SIGKILL of one agent process, restarted (it resumes from its state file);
- ``physics``: SIGKILL of the physics server, restarted (it goes on from its memory file);
- ``supervisor``: SIGKILL of the supervisor, restarted with ``--resume`` (same ``--out``);
- ``partition``: the agent of one edge runs in a network namespace of this script's own
  (a veth pair with addresses it assigns) and is cut off for longer than the link's lease
  (Zenoh's 10 s: the router drops its session and its token), then restored (only as root
  with a working ``ip netns``; skipped, and said so, otherwise);
- ``duplicate``: always on: the observer's session hears the run's ``edge/*/free`` and
  ``edge/*/clamped`` puts and some of them are put again after a random delay, **with the
  physics server's credentials** (a role that may put lengths);
- ``forge``: always on: sessions with two agents' own credentials put, at every clamped
  phase they hear on their own edge's key, messages that speak for someone else on their
  own ``reply`` and ``state`` keys: another edge's ``actuated`` (with the step's request
  id), ``refused`` and ``state``, and their own ``state`` at step 2^40 (PROTOCOL.md
  section 3, "Identity": every receiver drops them).

The truth is the fault-free in-process run (``supervisor.pytest_plugin.inproc_summary``):
the bus run must end with the same halting rule, the same number of steps and the same L
to the bit, and its steps.jsonl must hold every step exactly once. Exit status 0 only if
every run did; 1 otherwise (usable as a smoke test). Traffic: 127.0.0.1 and the namespace's
veth pair only. Every process is stopped by its pid (Stack), the namespace removed.
"""
from __future__ import annotations

import argparse
import hashlib
import heapq
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import zenoh

from edge_agent import protocol as p
from edge_agent.protocol.identity import forgery
from physics_server.scenes import load_scene
from supervisor.pytest_plugin import inproc_summary
from supervisor.runtime.launcher import Stack, agent_name, free_port
from supervisor.security.files import private_dir, write_client, write_router
from supervisor.security.policy import agent_user

SCENES = (("symmetry-sim", 32), ("nonlinear-39", 24))  # (scene, --steps; nonlinear-39 halts before)
KINDS = ("agent", "physics", "supervisor", "partition")
FAULTS_PER_RUN = 4
RUN_DEADLINE_S = 300.0      # one run, faults included, at most this long
PARTITION_S = (12.0, 16.0)  # how long an agent is cut off: past Zenoh's 10 s lease
FORGERS = 2                 # agents whose credentials forge, per run
BEYOND = 2 ** 40            # the step of a forged state
DUP_PROBABILITY = 0.3       # of a seen free/clamped message being put again
DUP_DELAY_S = (0.0, 0.4)
DUP_MAX = 2000              # re-puts per run, at most


# --- a network namespace of our own (the approach of tests/test_bus_netns.py) ----------------
class Namespace:
    """A namespace joined to the host by a veth pair on a /30 this script assigns. ``cut``
    takes the namespace's end down (its packets go nowhere; the host's route to the /30
    stays, marked linkdown, so nothing to those addresses leaves by another way)."""

    def __init__(self, tag: int):
        self.ns, self.host_if, self.ns_if = f"chaos{tag}", f"chh{tag}", f"chn{tag}"
        self.host, self.guest = f"10.203.{tag % 250}.1", f"10.203.{tag % 250}.2"
        self.up = False

    @staticmethod
    def available() -> tuple[bool, str]:
        if os.geteuid() != 0:
            return False, "not root"
        if shutil.which("ip") is None:
            return False, "no ip command"
        return True, ""

    def _ip(self, *args: str, inside: bool = False) -> None:
        argv = ["ip", "netns", "exec", self.ns, "ip", *args] if inside else ["ip", *args]
        subprocess.run(argv, check=True, capture_output=True, timeout=20)

    def create(self) -> None:
        self._ip("netns", "add", self.ns)
        self.up = True
        self._ip("link", "add", self.host_if, "type", "veth", "peer", "name", self.ns_if)
        self._ip("link", "set", self.ns_if, "netns", self.ns)
        self._ip("addr", "add", f"{self.host}/30", "dev", self.host_if)
        self._ip("link", "set", self.host_if, "up")
        self._ip("addr", "add", f"{self.guest}/30", "dev", self.ns_if, inside=True)
        self._ip("link", "set", self.ns_if, "up", inside=True)
        self._ip("link", "set", "lo", "up", inside=True)

    def cut(self) -> None:
        self._ip("link", "set", self.ns_if, "down", inside=True)

    def restore(self) -> None:
        self._ip("link", "set", self.ns_if, "up", inside=True)

    def wrapper(self) -> list[str]:
        return ["ip", "netns", "exec", self.ns]

    def remove(self) -> None:
        if self.up:
            subprocess.run(["ip", "link", "del", self.host_if], capture_output=True, timeout=20)
            subprocess.run(["ip", "netns", "del", self.ns], capture_output=True, timeout=20)
            self.up = False


# --- the duplicator and the forgers ------------------------------------------------------------
class Duplicator:
    """Re-puts some of the run's free/clamped messages after a random delay (each distinct
    payload at most once, so its own puts, heard again, are not duplicated again): heard with
    ``hear`` (the observer's session), put with ``put`` (the physics server's credentials)."""

    def __init__(self, hear: zenoh.Session, put: zenoh.Session, run: str, rng: random.Random):
        self.session, self.run, self.rng = put, run, rng
        self.seen: set[bytes] = set()
        self.queue: list[tuple[float, int, str, bytes]] = []
        self.lock = threading.Condition()
        self.done = threading.Event()
        self.put = {"free": 0, "clamped": 0}
        self.heard = 0
        self._n = 0
        self._subs = [hear.declare_subscriber(p.edge_pattern(run, ch), self._on) for ch in ("free", "clamped")]
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _on(self, sample) -> None:
        data = sample.payload.to_bytes()
        digest = hashlib.sha1(data).digest()
        with self.lock:
            if digest in self.seen:
                return
            self.seen.add(digest)
            self.heard += 1
            if self._n >= DUP_MAX or self.rng.random() >= DUP_PROBABILITY:
                return
            self._n += 1
            heapq.heappush(self.queue, (time.monotonic() + self.rng.uniform(*DUP_DELAY_S), self._n,
                                        str(sample.key_expr), data))
            self.lock.notify()

    def _loop(self) -> None:
        while not self.done.is_set():
            with self.lock:
                if not self.queue:
                    self.lock.wait(0.2)
                    continue
                due, _, key, data = self.queue[0]
                wait = due - time.monotonic()
                if wait > 0:
                    self.lock.wait(min(wait, 0.2))
                    continue
                heapq.heappop(self.queue)
            try:
                self.session.put(key, data)
                self.put[key.rsplit("/", 1)[-1]] += 1
            except zenoh.ZError:
                pass

    def close(self) -> None:
        self.done.set()
        self._thread.join(5)
        for sub in self._subs:
            sub.undeclare()


class Forger:
    """A session with agent ``edge``'s own credentials: at the first clamped length of each
    step it hears on its own key, it puts on its own ``reply`` key another edge's
    ``actuated`` (the step's request id, L at its range's end), ``refused`` and ``state``,
    and its own ``state`` at step 2^40, and on its own ``state`` key another edge's state."""

    def __init__(self, session: zenoh.Session, run: str, edge: str, others: list[str], rng: random.Random):
        self.session, self.run, self.edge, self.others, self.rng = session, run, edge, others, rng
        self.sent = 0
        self.steps: set[int] = set()
        self.lock = threading.Lock()
        self._sub = session.declare_subscriber(p.clamped_key(run, edge), self._on)

    def _on(self, sample) -> None:
        try:
            clamped = p.decode(sample.payload.to_bytes(), run=self.run)
        except Exception:  # noqa: BLE001  (not ours to judge here)
            return
        with self.lock:
            if clamped.step in self.steps:
                return  # a re-send or a duplicate
            self.steps.add(clamped.step)
            other = self.rng.choice(self.others)
        run, step, reply = self.run, clamped.step, p.reply_key(self.run, self.edge)

        def state(edge: str, at: int) -> p.AgentState:
            return p.AgentState(run=run, step=at, edge=edge, configured=True, L=1.0, pending_step=None,
                                pending_task=None)
        forged = [(reply, p.Actuated(run=run, step=step, task=clamped.task, edge=other, L=1.0, dL_requested=0.0,
                                     dL_done=0.0, saturated=False, re=clamped.id)),
                  (reply, p.Refused(run=run, step=step, edge=other, about="clamped", reason="bad_value",
                                    text="forged", re=clamped.id)),
                  (reply, state(other, step)), (reply, state(self.edge, BEYOND)),
                  (p.state_key(run, self.edge), state(other, step))]
        for key, message in forged:
            try:
                self.session.put(key, message.to_wire())
                with self.lock:
                    self.sent += 1
            except zenoh.ZError:
                pass

    def close(self) -> None:
        self._sub.undeclare()


class Tokens:
    """The run's liveliness tokens, as the observer is told of them (a liveliness
    subscriber: its role may not ask the physics server's token)."""

    def __init__(self, session: zenoh.Session, run: str):
        self.up: set[str] = set()
        self.cond = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(f"{p.run_prefix(run)}/**", self._on, history=True)

    def _on(self, sample) -> None:
        with self.cond:
            (self.up.add if sample.kind == zenoh.SampleKind.PUT else self.up.discard)(str(sample.key_expr))
            self.cond.notify_all()

    def wait(self, key: str, up: bool, limit_s: float, give_up=lambda: False) -> bool:
        deadline = time.monotonic() + limit_s
        with self.cond:
            while (key in self.up) != up:
                left = deadline - time.monotonic()
                if left <= 0 or give_up():
                    return False
                self.cond.wait(min(left, 0.1))
        return True

    def close(self) -> None:
        self._sub.undeclare()


# --- one run -------------------------------------------------------------------------------------
@dataclass
class Fault:
    kind: str
    at_step: int
    phase: str = "free"  # lands once the first reply of this phase of at_step is heard
    target: str = ""
    injected: bool = False
    note: str = ""
    seconds: float = 0.0


@dataclass
class RunResult:
    index: int
    scene: str
    seed: int
    faults: list[Fault] = field(default_factory=list)
    duplicates: dict = field(default_factory=dict)
    forged: int = 0           # forgeries sent with agents' own credentials
    forgeries_counted: int = -1  # what the last supervisor's summary counted (-1: no summary)
    returncode: Optional[int] = None
    halted: str = ""
    halted_ref: str = ""
    steps_expected: int = 0
    rows: list[int] = field(default_factory=list)
    max_dL: float = float("nan")
    wall_s: float = 0.0
    error: str = ""

    @property
    def rows_ok(self) -> bool:
        return self.rows == list(range(1, self.steps_expected + 1))

    @property
    def ok(self) -> bool:
        return (not self.error and self.returncode == 0 and self.halted == self.halted_ref and self.rows_ok
                and self.max_dL == 0.0)


def rows_of(path: Path) -> list[int]:
    """Step numbers of the complete lines of steps.jsonl (a torn last line is not counted)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(int(json.loads(line)["step"]))
        except (ValueError, KeyError, TypeError):
            pass
    return out


def plan(rng: random.Random, index: int, last_step: int, kinds: tuple[str, ...]) -> list[Fault]:
    """FAULTS_PER_RUN faults at distinct steps in 1..last_step-1; the run's first kind goes
    round the list (so every kind comes up across runs), the others are drawn."""
    chosen = [kinds[index % len(kinds)]] + [rng.choice(kinds) for _ in range(FAULTS_PER_RUN - 1)]
    span = list(range(1, max(2, last_step)))
    steps = sorted(rng.sample(span, min(len(chosen), len(span))))
    rng.shuffle(chosen)
    return [Fault(kind, step, rng.choice(("free", "clamped"))) for kind, step in zip(chosen, steps)]


class Progress:
    """The furthest (step, phase) any agent has replied to, heard on ``edge/*/reply``: a
    fault lands within the step it was planned for (steps take ~0.1 s here)."""

    RANK = {p.FreeAck.KIND: 0, p.Actuated.KIND: 1}

    def __init__(self, session: zenoh.Session, run: str):
        self.run = run
        self.at = (0, -1)
        self.cond = threading.Condition()
        self._sub = session.declare_subscriber(p.edge_pattern(run, "reply"), self._on)

    def _on(self, sample) -> None:
        try:
            msg = p.decode(sample.payload.to_bytes(), run=self.run)
        except Exception:  # noqa: BLE001  (not ours to judge here)
            return
        if forgery(self.run, str(sample.key_expr), msg) is not None:
            return  # a forger's: not the run's progress
        rank = self.RANK.get(msg.KIND)
        if rank is None:
            return
        with self.cond:
            if (msg.step, rank) > self.at:
                self.at = (msg.step, rank)
                self.cond.notify_all()

    def wait(self, step: int, phase: str, done, deadline: float) -> bool:
        """True once a reply of (step, phase) or later was heard; False if ``done()`` or past deadline."""
        goal = (step, 0 if phase == "free" else 1)
        with self.cond:
            while self.at < goal:
                if done() or time.monotonic() > deadline:
                    return False
                self.cond.wait(0.05)
        return True

    def close(self) -> None:
        self._sub.undeclare()


class ChaosRun:
    def __init__(self, index: int, scene: str, seed: int, steps: int, rng: random.Random, work: Path,
                 ns: Optional[Namespace], kinds: tuple[str, ...], log_level: str = "WARNING",
                 deadline_s: float = RUN_DEADLINE_S):
        self.log_level, self.deadline_s = log_level, deadline_s
        self.index, self.scene, self.seed, self.steps, self.rng = index, scene, seed, steps, rng
        self.work, self.ns = work, ns
        self.kinds = kinds
        self.run = f"chaos{os.getpid()}-{index}"
        self.out = work / "record"
        self.edges = [str(int(e)) for e in load_scene(scene, seed=seed).tunable]
        self.guest = self.edges[-1] if ns is not None else None  # the edge whose agent may be cut off
        self.sup_n = 0
        self.stack: Optional[Stack] = None

    def train_argv(self, resume: bool = False) -> list[str]:
        return [self.scene, "--seed", str(self.seed), "--steps", str(self.steps), "--out", str(self.out),
                "--retry", "1.0", "--json"] + (["--resume"] if resume else [])

    def start_supervisor(self, resume: bool = False) -> None:
        self.sup_n += 1
        stdout = open(self.work / f"supervisor-{self.sup_n}.out", "wb")
        try:
            self.stack.start_supervisor(self.train_argv(resume), stdout=stdout)
        finally:
            stdout.close()  # the child has its own copy

    def start_agent(self, edge: str) -> None:
        if edge == self.guest:
            self.stack.start_agent([edge], config=str(self.guest_config), wrapper=self.ns.wrapper())
        else:
            self.stack.start_agent([edge])

    def start_router(self) -> None:
        """The run's users and access control (every edge an agent process of its own); the
        router listens on 127.0.0.1 and, for the namespace's agent, on the veth's host end."""
        st = self.stack
        st.secure(self.edges)
        port = free_port()
        listen = [f"tcp/127.0.0.1:{port}"] + ([f"tcp/{self.ns.host}:{port}"] if self.ns is not None else [])
        st.start_router(config=str(write_router(private_dir(st.security_dir), st.policy, listen)))
        st.set_endpoint(listen[0])
        if self.ns is not None:  # the guest's own credentials, connecting through the namespace's link
            self.guest_config = write_client(private_dir(self.work / "guest"), st.policy, agent_user(self.guest),
                                             [listen[1]])

    def open_as(self, role: str) -> zenoh.Session:
        return zenoh.open(zenoh.Config.from_file(self.stack.role_config(role)))

    def token_gone(self, tokens: Tokens, key: str, limit_s: float = 15.0) -> bool:
        return tokens.wait(key, False, limit_s)

    def token_back(self, tokens: Tokens, key: str, proc, limit_s: float = 30.0) -> bool:
        return tokens.wait(key, True, limit_s, give_up=lambda: proc.poll() is not None)

    def inject(self, fault: Fault, session: Tokens) -> None:
        st = self.stack
        started = time.monotonic()
        if fault.kind == "agent":
            edge = self.rng.choice(self.edges)
            fault.target = f"edge {edge}"
            name = agent_name([edge])
            st.kill(name)
            if not self.token_gone(session, p.agent_token(self.run, edge)):
                fault.note = "its token stayed"
            for attempt in range(3):  # a restart refused as "already held" (exit 3) is tried again
                self.start_agent(edge)
                if self.token_back(session, p.agent_token(self.run, edge), st.procs[name]):
                    break
                code = st.procs[name].poll()
                if code is None:
                    fault.note = "restarted, token not back in 30 s"
                    break
                if code != 3 or st.procs["supervisor"].poll() is not None:
                    fault.note = f"the restarted agent exited {code} (the run had halted)"
                    break
                fault.note = "restart refused as already held (exit 3), tried again"
                time.sleep(1.0)
        elif fault.kind == "physics":
            fault.target = "physics server"
            st.kill("physics")
            if not self.token_gone(session, p.physics_token(self.run)):
                fault.note = "its token stayed"
            st.start_physics(self.scene, seed=self.seed)
        elif fault.kind == "supervisor":
            fault.target = "supervisor"
            st.kill("supervisor")
            self.start_supervisor(resume=True)
        elif fault.kind == "partition":
            fault.target = f"edge {self.guest} cut off"
            cut = self.rng.uniform(*PARTITION_S)
            token = p.agent_token(self.run, self.guest)
            self.ns.cut()
            try:  # the router drops the session once its lease runs out: the token goes
                gone = self.token_gone(session, token, cut)
                lost = time.monotonic() - started
                time.sleep(max(0.0, cut - lost))
            finally:
                self.ns.restore()
            back = self.token_back(session, token, self.stack.procs[agent_name([self.guest])])
            fault.note = f"{cut:.1f} s, " + (f"token gone at {lost:.1f} s" if gone else "token stayed") + \
                (f", back {time.monotonic() - started - cut:.1f} s after" if back else ", not back in 30 s")
        fault.injected = True
        fault.seconds = time.monotonic() - started

    def execute(self) -> RunResult:
        res = RunResult(self.index, self.scene, self.seed)
        ref = inproc_summary(self.scene, seed=self.seed, steps=self.steps)
        res.halted_ref, res.steps_expected = ref["halted"], int(ref["steps"])
        res.faults = plan(self.rng, self.index, res.steps_expected, self.kinds)
        t0 = time.monotonic()
        sessions: list[zenoh.Session] = []
        forgers: list[Forger] = []
        with Stack(self.run, self.work / "stack", log_level=self.log_level) as st:
            self.stack = st
            try:
                self.start_router()
                st.start_physics(self.scene, seed=self.seed)
                for edge in self.edges:
                    self.start_agent(edge)
                observer, physics = self.open_as("observer"), self.open_as("physics")
                sessions += [observer, physics]
                tokens = Tokens(observer, self.run)
                dup = Duplicator(observer, physics, self.run, random.Random(self.rng.random()))
                for edge in self.rng.sample([e for e in self.edges if e != self.guest], FORGERS):
                    own = self.open_as(agent_user(edge))
                    sessions.append(own)
                    forgers.append(Forger(own, self.run, edge, [e for e in self.edges if e != edge],
                                          random.Random(self.rng.random())))
                self.start_supervisor()
                deadline = t0 + self.deadline_s
                progress = Progress(observer, self.run)
                for fault in res.faults:
                    landed = progress.wait(fault.at_step, fault.phase,
                                           lambda: st.procs["supervisor"].poll() is not None, deadline)
                    if landed and st.procs["supervisor"].poll() is None:
                        self.inject(fault, tokens)
                    else:
                        fault.note = fault.note or "not injected: the run had ended"
                sup = st.procs["supervisor"]
                try:
                    res.returncode = sup.wait(max(1.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    res.error = f"no end within {self.deadline_s:.0f} s"
                dup.close()
                progress.close()
                tokens.close()
                res.duplicates = {"heard": dup.heard, **dup.put}
                for forger in forgers:
                    forger.close()
                res.forged = sum(forger.sent for forger in forgers)
            except Exception as exc:  # noqa: BLE001  (reported, the run counts as failed)
                res.error = f"{type(exc).__name__}: {exc}"
            finally:
                for session in sessions:
                    session.close()
                res.wall_s = time.monotonic() - t0
                self.logs = {name: st.log(name) for name in st.procs}
        res.rows = rows_of(self.out / "steps.jsonl")
        summary = self._summary()
        if summary is not None:
            res.halted = summary.get("halted", "")
            res.forgeries_counted = int(summary.get("bus", {}).get("forgeries", -1))
            if summary.get("L_final") is not None and len(summary["L_final"]) == len(ref["L_final"]):
                res.max_dL = float(np.max(np.abs(np.asarray(summary["L_final"], float)
                                                 - np.asarray(ref["L_final"], float)), initial=0.0))
            if summary.get("halted") == "failed" and not res.error:
                res.error = f"halted failed: {summary.get('halt_message', '')}"
        elif not res.error:
            res.error = "no summary"
        return res

    def _summary(self) -> Optional[dict]:
        lines = (self.work / f"supervisor-{self.sup_n}.out").read_text(errors="replace").strip().splitlines()
        for line in reversed(lines):
            try:
                return json.loads(line)
            except ValueError:
                continue
        path = self.out / "summary.json"
        return json.loads(path.read_text()) if path.exists() else None


# --- the report ----------------------------------------------------------------------------------
def table(results: list[RunResult]) -> str:
    head = ("| run | scene | seed | faults injected (at step) | dup re-puts | forged (counted by the last "
            "supervisor) | steps rec/exp | halted | max abs(L - L_ref) | wall s | ok |")
    lines = [head, "| " + " | ".join(["---"] * 11) + " |"]
    for r in results:
        faults = ", ".join(f"{f.kind}@{f.at_step}{f.phase[0]}" + (f" ({f.target}{', ' + f.note if f.note else ''})"
                                                     if f.injected else " (not injected)") for f in r.faults)
        dups = r.duplicates.get("free", 0) + r.duplicates.get("clamped", 0)
        rows = f"{len(r.rows)}/{r.steps_expected}" + ("" if r.rows_ok else " (missing/duplicated rows!)")
        counted = "-" if r.forgeries_counted < 0 else str(r.forgeries_counted)
        lines.append(f"| {r.index} | {r.scene} | {r.seed} | {faults} | {dups} | {r.forged} ({counted}) | {rows} | "
                     f"{r.halted or '-'} | "
                     f"{r.max_dL:.1e} | {r.wall_s:.1f} | {'yes' if r.ok else 'NO: ' + (r.error or 'differs')} |")
    return "\n".join(lines)


def totals(results: list[RunResult], skipped: str = "") -> str:
    kinds = list(KINDS) + ["duplicate", "forge"]
    injected = {k: 0 for k in kinds}
    survived = {k: 0 for k in kinds}
    for r in results:
        for f in r.faults:
            if f.injected:
                injected[f.kind] += 1
                survived[f.kind] += int(r.ok)
        n = r.duplicates.get("free", 0) + r.duplicates.get("clamped", 0)
        injected["duplicate"] += n
        survived["duplicate"] += n if r.ok else 0
        injected["forge"] += r.forged
        survived["forge"] += r.forged if r.ok else 0
    finite = [r.max_dL for r in results if np.isfinite(r.max_dL)]
    lines = ["| fault | injected | survived |", "| --- | --- | --- |"]
    lines += [f"| {k} | {injected[k]} | {survived[k]}"
              + (f" (skipped: {skipped})" if k == "partition" and skipped else "") + " |" for k in kinds]
    lines.append("")
    lines.append(f"runs completed and equal to the reference: {sum(r.ok for r in results)}/{len(results)}; "
                 f"max abs(L_final - L_reference) over all runs: {max(finite) if finite else float('nan'):.1e}; "
                 f"step rows lost or duplicated: {sum(not r.rows_ok for r in results)} run(s); "
                 f"wall {sum(r.wall_s for r in results):.1f} s")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="also print every run's result as one JSON line")
    ap.add_argument("--keep", action="store_true", help="keep the work directory (logs, records)")
    ap.add_argument("--only", type=int, action="append", default=None,
                    help="run only run N of the seeded series (repeatable): to look at one again")
    ap.add_argument("--log-level", default="WARNING", help="the components' log level (INFO to look closer)")
    ap.add_argument("--run-deadline", type=float, default=RUN_DEADLINE_S, help="seconds one run may take")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    ns, why = None, ""
    ok, why = Namespace.available()
    root = Path(tempfile.mkdtemp(prefix="clnet-chaos-"))
    started = time.monotonic()
    results: list[RunResult] = []
    try:
        if ok:
            ns = Namespace(os.getpid() % 10000)
            try:
                ns.create()
            except (subprocess.SubprocessError, OSError) as exc:
                why = f"ip netns failed: {getattr(exc, 'stderr', b'') or exc}"
                ns.remove()
                ns = None
        kinds = KINDS if ns is not None else tuple(k for k in KINDS if k != "partition")
        print(f"bench_chaos: {args.runs} run(s), seed {args.seed}; the secured bus (access control, a user "
              f"a role; duplicates put as the physics server, forgeries as {FORGERS} agents); partition: "
              f"{'on (namespace ' + ns.ns + ')' if ns else 'skipped (' + why + ')'}", file=sys.stderr, flush=True)
        for i in range(args.runs):
            scene, steps = SCENES[i % len(SCENES)]
            seed = rng.randrange(1, 100)
            run_rng = random.Random(rng.random())
            if args.only and i not in args.only:
                continue
            run = ChaosRun(i, scene, seed, steps, run_rng, root / f"run{i}", ns, kinds,
                           log_level=args.log_level, deadline_s=args.run_deadline)
            res = run.execute()
            results.append(res)
            faults = ", ".join(f"{f.kind}@{f.at_step}{f.phase[0]}{'' if f.injected else '(not injected)'}" for f in res.faults)
            print(f"run {i}: {scene} seed {seed}: exit {res.returncode}, halted {res.halted or '-'} "
                  f"(ref {res.halted_ref}), rows {len(res.rows)}/{res.steps_expected}, max |dL| {res.max_dL:.1e}, "
                  f"faults {faults}, duplicates {res.duplicates}, forged {res.forged} (counted "
                  f"{res.forgeries_counted}), {res.wall_s:.1f} s"
                  f"{'' if res.ok else ' FAILED: ' + (res.error or 'differs')}", file=sys.stderr, flush=True)
            if not res.ok:
                for name, text in run.logs.items():
                    if name not in ("supervisor", "physics") and "ERROR" not in text:
                        continue
                    tail = [ln for ln in text.splitlines() if ln.strip() and "waiting for" not in ln][-8:]
                    if tail:
                        print(f"  --- {name} log (last lines):\n    " + "\n    ".join(tail), file=sys.stderr)
            if args.json:
                print(json.dumps({"run": i, "scene": scene, "seed": seed, "ok": res.ok, "returncode": res.returncode,
                                  "halted": res.halted, "halted_ref": res.halted_ref, "rows": res.rows,
                                  "steps_expected": res.steps_expected, "max_dL": res.max_dL,
                                  "faults": [f.__dict__ for f in res.faults], "duplicates": res.duplicates,
                                  "forged": res.forged, "forgeries_counted": res.forgeries_counted,
                                  "wall_s": res.wall_s, "error": res.error}), flush=True)
    finally:
        if ns is not None:
            ns.remove()
        if not args.keep and all(r.ok for r in results):
            shutil.rmtree(root, ignore_errors=True)
        else:
            print(f"bench_chaos: work directory kept: {root}", file=sys.stderr)
    print()
    print(table(results))
    print()
    print(totals(results, "" if ns is not None or not results else (why or "no namespace")))
    print(f"\ntotal wall time {time.monotonic() - started:.1f} s")
    return 0 if results and all(r.ok for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
