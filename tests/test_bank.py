"""AgentBank against one EdgeAgent per edge: every reply, field by field and bit for bit.

Property tests (hypothesis) drive random message sequences through both and compare each
reply, exception and the full state (``snapshot``, bit for bit) after every message; the
vectorised phase calls are compared with the per-edge replies the same way. Without
hypothesis installed, the same checks run on seeded random sequences.
"""
from __future__ import annotations

import json
import math
import os
import random
import struct
import subprocess
import sys
from dataclasses import fields, replace
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
import pytest

from edge_agent.core.agent import EdgeAgent, handle_batch
from edge_agent.bank.arrays import AgentBank
from edge_agent.errors import MalformedMessage
from edge_agent.protocol import (Batch, ClampedLength, Configure, FreeAck, FreeLength, Message, Reason,
                                 Refused)

try:
    from hypothesis import HealthCheck, given, settings, strategies as st
except ImportError:  # the test extra may not have it: the seeded-random tests below still run
    st = None

ROOT = Path(__file__).resolve().parents[1]
RUN = "r1"
EDGES = ("0", "1", "2")
EXAMPLES = int(os.environ.get("CLNET_BANK_EXAMPLES", "600"))  # more for a long run: CLNET_BANK_EXAMPLES=20000


# ---------------------------------------------------------------- bit-for-bit comparison
def assert_same(a: Any, b: Any, where: str = "reply") -> None:
    """Equal types and values; floats by their 64 bits (0.0 is not -0.0)."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} != {type(b).__name__} ({a!r} vs {b!r})"
    if isinstance(a, float):
        assert struct.pack("<d", a) == struct.pack("<d", b), f"{where}: {a!r} != {b!r} bitwise"
    elif isinstance(a, Message):
        for f in fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, dict):
        assert sorted(a) == sorted(b), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{where}: length {len(a)} != {len(b)}"
        for k, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{k}]")
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def outcome(call: Callable[[], Any]) -> tuple[str, Any]:
    try:
        return "reply", call()
    except Exception as exc:  # noqa: BLE001 - the agent's own exceptions must be the bank's too
        return "raised", (type(exc), str(exc))


def without_move_journal(snapshot: dict) -> dict:
    """The agent's snapshot less its move journal: a bank moves in memory and journals a
    batch as a whole, its state file written once per batch (docs/ACTUATORS.md, "Journal and
    resume"); everything else must be the same."""
    return {k: v for k, v in snapshot.items() if k != "move"}


def assert_states_same(agents: dict[str, EdgeAgent], bank: AgentBank) -> None:
    for i, e in enumerate(bank.edges):
        assert_same(without_move_journal(agents[e].snapshot()), bank.snapshot(i), f"edge {e} snapshot")
        assert_same(agents[e].state(), bank.state(i), f"edge {e} state")
        assert_same(agents[e].L, bank.position(i), f"edge {e} L")
        assert agents[e].revision == int(bank.revision[i]), f"edge {e} revision"


# ---------------------------------------------------------------- message sequences
def _grid_is_sane(L: float, lo: float, hi: float, q: float) -> bool:
    """False where SimulatedTurnbuckle itself would loop for ages: a grid index far beyond
    2**53 but finite, or whole steps far below a float's resolution (plateaus of
    L + n q). An end whose index overflows raises at once, which is tested; the lower end
    is computed first."""
    if not 0 <= lo < hi or not lo <= L <= hi or not q > 0:
        return True   # refused before any turnbuckle is built, or continuous
    for end in (lo, hi):
        with np.errstate(over="ignore"):
            ratio = abs((end - L) / q)
        if math.isinf(ratio):
            return True
        if ratio > 1e18 or max(math.ulp(L), math.ulp(end)) / q > 1e6:
            return False
    return True


SPECIAL_S = [0.0, -0.0, 1.0, 1.5, 2.0, 2.5, -1.0, 1e308, 5e-324, 0.999999999]
SPECIAL_ALPHA = [0.0, -0.0, 0.1, 0.5, 1.0, 3.0, 1e300, -0.5]
SPECIAL_Q = [0.0, -0.0, 0.01, 0.1, 0.3, 1 / 3, 0.7, 1e-15, 5e-324, -0.1]


def configure_msg(edge: str, step: int, alpha: float, lo: float, width: float, frac: float, q: float,
                  spoil: int) -> Configure:
    hi = lo + width
    L = lo + frac * width
    if spoil == 1:
        lo, hi = hi, lo          # L_min >= L_max
    elif spoil == 2:
        L = hi + 1.0             # outside the range
    elif spoil == 3:
        lo = -lo - 1.0           # negative L_min
    if not _grid_is_sane(L, lo, hi, q):
        q = 0.0
    return Configure(run=RUN, step=step, edge=edge, alpha=alpha, L=L, L_min=lo, L_max=hi, quantum=q, id=rid(step))


def rid(n: int) -> str:
    """A request id that varies with the step, "" (none) among them."""
    return ("", "t.1.free", "t.2.clamped")[n % 3]


def other_msg(kind: str, edge: str, step: int, task: str, s: float) -> Message:
    if kind == "free":
        return FreeLength(run=RUN, step=step, task=task, edge=edge, s=s, id=rid(step))
    if kind == "clamped":
        return ClampedLength(run=RUN, step=step, task=task, edge=edge, s=s, id=rid(step + 1))
    if kind == "wrong_run":
        return FreeLength(run="other", step=step, task=task, edge=edge, s=s)
    return FreeAck(run=RUN, step=step, task=task, edge=edge, s=s)   # a kind an agent does not handle


def run_messages(ops: list[tuple]) -> int:
    """Feed ``ops`` to both sides; every outcome and the whole state compared after each."""
    agents = {e: EdgeAgent(RUN, e) for e in EDGES}
    bank = AgentBank(RUN, EDGES)
    sent: dict[str, list[Message]] = {e: [] for e in EDGES}
    for op in ops:
        edge = EDGES[op[1]]
        for message in expand(op, edge, sent[edge], agents[edge].completed_step):
            sent[edge].append(message)
            mine, theirs = outcome(lambda: bank.handle(message)), outcome(lambda: agents[edge].handle(message))
            assert_same(theirs, mine, f"{message!r} ->")
            assert_states_same(agents, bank)
    return len(ops)


def expand(op: tuple, edge: str, sent: list[Message], completed: int) -> list[Message]:
    """An op's messages. "cycle": a free and a clamped length a few steps after the last
    completed one (the clamped one sometimes of another task or step), the usual traffic."""
    if op[0] == "repeat":  # the same message again; every third time under another request id
        if not sent:
            return []
        again = sent[-1 - op[2] % len(sent)]
        return [replace(again, id="other.id") if op[2] % 3 == 2 and hasattr(again, "id") else again]
    if op[0] == "configure":
        return [configure_msg(edge, *op[2:])]
    if op[0] == "cycle":
        gap, task, other_task, other_step, s_free, s_clamped = op[2:]
        step = min(completed + gap, 2**63 - 2)
        return [FreeLength(run=RUN, step=step, task=task, edge=edge, s=s_free, id=rid(step)),
                ClampedLength(run=RUN, step=step + other_step, task=other_task, edge=edge, s=s_clamped,
                              id=rid(step + 1))]
    return [other_msg(op[0], edge, *op[2:])]


def random_ops(rng: random.Random, n: int) -> list[tuple]:
    """Seeded sequences of the same shapes as the hypothesis strategy."""
    ops = []
    for _ in range(n):
        edge, step, task = rng.randrange(len(EDGES)), rng.randrange(8), rng.choice("ab")
        s = rng.choice(SPECIAL_S) if rng.random() < 0.3 else rng.uniform(0, 4)
        kind = rng.choices(["configure", "free", "clamped", "repeat", "wrong_run", "unexpected", "cycle"],
                           [2, 2, 2, 3, 0.3, 0.3, 6])[0]
        if kind == "configure":
            ops.append((kind, edge, step, rng.choice(SPECIAL_ALPHA), rng.choice([0.0, -0.0, 0.5, 1.0, 1e-300]),
                        rng.choice([1.0, 2.0, 3.0, 1e-9]), rng.choice([0.0, 0.5, 1.0, 0.25, 0.1]),
                        rng.choice(SPECIAL_Q), rng.choices([0, 1, 2, 3], [10, 1, 1, 1])[0]))
        elif kind == "repeat":
            ops.append((kind, edge, rng.randrange(4)))
        elif kind == "cycle":
            ops.append((kind, edge, rng.choice([0, 1, 1, 1, 2]), task, rng.choice("aab"), rng.choice([0, 0, 0, 1]),
                        rng.uniform(0, 3), rng.choice(SPECIAL_S) if rng.random() < 0.2 else rng.uniform(0, 3)))
        else:
            ops.append((kind, edge, step, task, s))
    return ops


def test_messages_seeded_random() -> None:
    for seed in range(60):
        run_messages(random_ops(random.Random(seed), 60))


def test_special_cases_raise_and_refuse_alike() -> None:
    """An actuator that cannot be built (overflowing grid) and an update too large for a
    reply raise in both, leaving the same state; a grid finer than int64 uses the scalar path."""
    ops = [("configure", 0, 0, 0.5, 0.0, 1.0, 0.5, 5e-324, 0),     # OverflowError in the turnbuckle
           ("configure", 1, 0, 1e300, 0.0, 2.0, 0.5, 0.0, 0),
           ("free", 1, 1, "a", 0.0), ("clamped", 1, 1, "a", 1e308),   # alpha (s_C - s_F) = inf
           ("clamped", 1, 1, "a", 1e308), ("repeat", 1, 1),
           ("configure", 2, 0, 0.3, 0.0, 1.0, 0.5, 1e-17, 0),       # grid index ~5e16: scalar turnbuckle
           ("free", 2, 1, "a", 1.0), ("clamped", 2, 1, "b", 1.0), ("clamped", 2, 1, "a", 1.3),
           ("configure", 0, 0, 0.5, 0.0, 1.0, 0.5, 0.1, 0), ("configure", 0, 0, 0.5, 0.0, 1.0, 0.5, 0.1, 0)]
    assert run_messages(ops) == len(ops)


if st is not None:
    _step, _edge = st.integers(0, 7), st.integers(0, len(EDGES) - 1)
    _s = st.one_of(st.sampled_from(SPECIAL_S), st.floats(0.0, 4.0))
    _configure = st.tuples(st.just("configure"), _edge, _step, st.sampled_from(SPECIAL_ALPHA),
                           st.one_of(st.sampled_from([0.0, -0.0, 1e-300]), st.floats(0.0, 2.0)),
                           st.one_of(st.sampled_from([1e-9, 1.0]), st.floats(1e-6, 4.0)),
                           st.one_of(st.sampled_from([0.0, 1.0, 0.5]), st.floats(0.0, 1.0)),
                           st.sampled_from(SPECIAL_Q), st.sampled_from([0, 0, 0, 0, 0, 0, 1, 2, 3]))
    _other = st.tuples(st.sampled_from(["free", "free", "clamped", "clamped", "wrong_run", "unexpected"]),
                       _edge, _step, st.sampled_from(["a", "b"]), _s)
    _cycle = st.tuples(st.just("cycle"), _edge, st.sampled_from([0, 1, 1, 1, 2]), st.sampled_from(["a", "b"]),
                       st.sampled_from(["a", "a", "a", "b"]), st.sampled_from([0, 0, 0, 1]), _s, _s)
    _op = st.one_of(_configure, _other, _cycle, _cycle, st.tuples(st.just("repeat"), _edge, st.integers(0, 3)))

    @settings(max_examples=EXAMPLES, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(st.lists(_op, min_size=1, max_size=50))
    def test_messages_property(ops: list[tuple]) -> None:
        run_messages(ops)


# ---------------------------------------------------------------- the vectorised phase calls
def per_edge(agents: dict[str, EdgeAgent], make: Callable[[int, str], Message]) -> list[tuple[str, Any]]:
    return [outcome(lambda: agents[e].handle(make(i, e))) for i, e in enumerate(agents)]


def assert_phase_same(bank: AgentBank, about: str, step: int, theirs: list, result, names: list[str]) -> None:
    """A vectorised result against the per-edge outcomes: refusals, then each reply's fields."""
    for i, (how, reply) in enumerate(theirs):
        if how == "raised":   # only an Actuated that cannot carry an infinite request
            assert reply[0] is MalformedMessage and not math.isfinite(result.dL_requested[i])
            assert i not in result.refusals
        elif isinstance(reply, Refused):
            assert_same(reply, bank.refused(i, about, step, result.refusals[i]), f"edge {i}")
        else:
            assert i not in result.refusals
            for name in names:
                value = getattr(result, name)[i]
                assert_same(getattr(reply, name), bool(value) if value.dtype == bool else float(value),
                            f"edge {i} {about}.{name}")


def run_phases(calls: list[tuple], n_edges: int) -> None:
    edges = tuple(str(i) for i in range(n_edges))
    agents, bank = {e: EdgeAgent(RUN, e) for e in edges}, AgentBank(RUN, edges)
    last: Optional[tuple] = None
    for call in calls:
        if call[0] == "repeat":
            if last is None:
                continue
            call = last
        last = call
        phase_call(agents, bank, call)


def phase_call(agents: dict[str, EdgeAgent], bank: AgentBank, call: tuple) -> None:
    """One vectorised call against the same message to each agent; then the whole state."""
    kind, step = call[0], call[1]
    if kind == "configure":
        alpha, L, lo, hi, q = (np.asarray(a, float) for a in call[2:])
        theirs = per_edge(agents, lambda i, e: Configure(
            run=RUN, step=step, edge=e, alpha=float(alpha[i]), L=float(L[i]), L_min=float(lo[i]),
            L_max=float(hi[i]), quantum=float(q[i])))
        assert_phase_same(bank, kind, step, theirs, bank.configure(step, alpha, L, lo, hi, q), ["L"])
    else:
        task, s = call[2], np.asarray(call[3], float)
        cls = FreeLength if kind == "free" else ClampedLength
        theirs = per_edge(agents, lambda i, e: cls(run=RUN, step=step, task=task, edge=e, s=float(s[i])))
        if kind == "free":
            assert_phase_same(bank, kind, step, theirs, bank.free(step, task, s), ["s"])
        else:
            assert_phase_same(bank, kind, step, theirs, bank.clamped(step, task, s),
                              ["L", "dL_requested", "dL_done", "saturated"])
    assert_states_same(agents, bank)


def random_phases(rng: random.Random, n_edges: int, n: int) -> list[tuple]:
    calls = []
    for _ in range(n):
        kind = rng.choices(["configure", "free", "clamped", "repeat"], [1, 4, 4, 2])[0]
        step = rng.randrange(10)
        if kind == "configure":
            lo = [rng.choice([0.0, -0.0, 0.5, 1.0]) for _ in range(n_edges)]
            hi = [x + rng.choice([1.0, 2.0, 0.3]) for x in lo]
            L = [a + rng.random() * (b - a) for a, b in zip(lo, hi)]
            if rng.random() < 0.3:
                L[rng.randrange(n_edges)] = -1.0   # one bad value
            calls.append((kind, step, [rng.choice(SPECIAL_ALPHA) for _ in range(n_edges)], L, lo, hi,
                          [rng.choice([0.0, -0.0, 0.01, 0.1, 1 / 3, 1e-15, -0.1]) for _ in range(n_edges)]))
        elif kind == "repeat":
            calls.append(("repeat",))
        else:
            calls.append((kind, step, rng.choice("ab"),
                          [rng.choice(SPECIAL_S) if rng.random() < 0.2 else rng.uniform(0, 3) for _ in range(n_edges)]))
    return calls


def test_phases_seeded_random() -> None:
    for seed in range(40):
        run_phases(random_phases(random.Random(seed), 6, 30), 6)


if st is not None:
    @settings(max_examples=EXAMPLES // 3, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow])
    @given(st.integers(0, 2**32 - 1), st.integers(1, 8), st.integers(1, 40))
    def test_phases_property(seed: int, n_edges: int, n_calls: int) -> None:
        run_phases(random_phases(random.Random(seed), n_edges, n_calls), n_edges)


def test_messages_and_phase_calls_mixed() -> None:
    """Single messages to some edges between whole-bank calls: one state, either way in."""
    n_edges = 4
    for seed in range(30):
        rng = random.Random(seed)
        edges = tuple(str(i) for i in range(n_edges))
        agents, bank = {e: EdgeAgent(RUN, e) for e in edges}, AgentBank(RUN, edges)
        sent: dict[str, list[Message]] = {e: [] for e in edges}
        items = [("call", c) for c in random_phases(rng, n_edges, 15) if c[0] != "repeat"] + \
            [("op", o) for o in random_ops(rng, 40)]
        rng.shuffle(items)
        for how, item in items:
            if how == "call":
                phase_call(agents, bank, item)
                continue
            edge = EDGES[item[1]]
            for message in expand(item, edge, sent[edge], agents[edge].completed_step):
                sent[edge].append(message)
                assert_same(outcome(lambda: agents[edge].handle(message)), outcome(lambda: bank.handle(message)))
            assert_states_same(agents, bank)


def test_training_like_sequence_gives_the_same_L() -> None:
    """Many steps of two alternating tasks, lengths that depend on L, quantised and continuous
    edges, some at their range ends: the vectorised calls against per-edge agents, bit for bit."""
    n = 64
    rng = np.random.default_rng(7)
    edges = tuple(str(i) for i in range(n))
    agents, bank = {e: EdgeAgent(RUN, e) for e in edges}, AgentBank(RUN, edges)
    lo, hi = rng.uniform(0.0, 0.5, n), rng.uniform(1.5, 2.0, n)
    L0 = rng.uniform(lo, hi)
    q = np.where(np.arange(n) % 2 == 0, 0.0, 0.01)
    for e, i in zip(edges, range(n)):
        agents[e].handle(Configure(run=RUN, step=0, edge=e, alpha=0.7, L=float(L0[i]), L_min=float(lo[i]),
                                   L_max=float(hi[i]), quantum=float(q[i])))
    bank.configure(0, 0.7, L0, lo, hi, q)
    target = rng.uniform(0.0, 2.5, n)
    for step in range(1, 81):
        task = "ab"[step % 2]
        L = bank.L
        s_free = L + 0.1 * np.sin(step + np.arange(n))
        s_clamped = s_free + 0.5 * (target - L) * (1.0 if task == "a" else 0.6)
        res_f = bank.free(step, task, s_free)
        res_c = bank.clamped(step, task, s_clamped)
        assert not res_f.refusals and not res_c.refusals
        for i, e in enumerate(edges):
            agents[e].handle(FreeLength(run=RUN, step=step, task=task, edge=e, s=float(s_free[i])))
            act = agents[e].handle(ClampedLength(run=RUN, step=step, task=task, edge=e, s=float(s_clamped[i])))
            assert_same(act.L, float(res_c.L[i]))
            assert_same(act.dL_requested, float(res_c.dL_requested[i]))
            assert_same(act.dL_done, float(res_c.dL_done[i]))
            assert act.saturated is bool(res_c.saturated[i])
    final = [agents[e].L for e in edges]
    assert_same(final, bank.L.tolist())
    assert bank.completed_step.tolist() == [80] * n


def test_a_long_run_keeps_the_id_tables_bounded_and_the_replies_exact() -> None:
    """A new request id every phase (as the supervisor sends) and a new task name every few
    steps: the bank's tables, which its state file writes at every save, stay bounded; every
    reply and state still equals the agents', including duplicates of the last request (its
    cached reply) and requests from long ago (stale), across a save and restore."""
    agents, bank = {e: EdgeAgent(RUN, e) for e in EDGES}, AgentBank(RUN, EDGES)

    def both(message: Message) -> None:
        edge = message.edge  # type: ignore[attr-defined]
        mine, theirs = outcome(lambda: bank.handle(message)), outcome(lambda: agents[edge].handle(message))
        assert_same(theirs, mine, f"{message!r} ->")

    for e, L in zip(EDGES, (0.5, 1.0, 1.5)):
        both(Configure(run=RUN, step=0, edge=e, alpha=0.3, L=L, L_min=0.0, L_max=2.0, quantum=0.0, id="cfg.0"))
    sent: list[Message] = []
    sizes = []
    for step in range(1, 301):
        task = f"t{step // 3}"   # 100 task names over the run
        for i, e in enumerate(EDGES):
            sent += [FreeLength(run=RUN, step=step, task=task, edge=e, s=1.0 + 0.01 * i, id=f"k.{step}.free"),
                     ClampedLength(run=RUN, step=step, task=task, edge=e, s=1.0 + 0.02 * ((step + i) % 5),
                                   id=f"k.{step}.clamped")]
            both(sent[-2])
            both(sent[-1])
        both(sent[-1])                 # a duplicate: the cached reply
        both(sent[-1 - 6 * (step // 2)])   # an older request: stale unless it is the last step's
        fixed, _, tables = bank.snapshot_parts()
        sizes.append((len(tables["rids"]), len(tables["tasks"])))
        if step == 150:   # a restart from the state in the middle of the run
            bank = AgentBank.from_snapshot_all(bank.snapshot_all())
        assert_states_same(agents, bank)
    assert max(r for r, _ in sizes) <= 64 and max(t for _, t in sizes) <= 64, sizes[-5:]
    assert min(r for r, _ in sizes[100:]) < 64, "the request-id table never dropped an entry"


# ---------------------------------------------------------------- smaller contracts
def test_batch_and_unknown_edges() -> None:
    agents, bank = {e: EdgeAgent(RUN, e) for e in EDGES}, AgentBank(RUN, EDGES)
    items = tuple(Configure(run=RUN, step=0, edge=e, alpha=0.5, L=1.0, L_min=0.0, L_max=2.0, quantum=0.0)
                  for e in EDGES + ("9",))
    batch = Batch(run=RUN, step=0, items=items)
    assert_same(handle_batch(agents, batch), bank.handle_batch(batch))
    with pytest.raises(KeyError):
        bank.handle(items[-1])
    with pytest.raises(TypeError):
        bank.handle("configure")  # type: ignore[arg-type]


def test_vectorised_calls_validate_before_changing_anything() -> None:
    bank = AgentBank(RUN, EDGES)
    bank.configure(0, 0.5, 1.0, 0.0, 2.0, 0.0)
    before = [bank.snapshot(i) for i in range(len(EDGES))]
    for bad in (lambda: bank.free(1, "a", [1.0, math.nan, 1.0]), lambda: bank.free(1, "", [1.0] * 3),
                lambda: bank.free(-1, "a", [1.0] * 3), lambda: bank.clamped(True, "a", [1.0] * 3),
                lambda: bank.configure(1, math.inf, 1.0, 0.0, 2.0, 0.0)):
        with pytest.raises(MalformedMessage):
            bad()
    assert_same(before, [bank.snapshot(i) for i in range(len(EDGES))])
    refused = bank.clamped(1, "a", [1.0] * 3).refusals
    assert sorted(refused) == [0, 1, 2] and {r.reason for r in refused.values()} == {Reason.NO_FREE_LENGTH}


def test_a_bank_edge_restores_as_an_edge_agent() -> None:
    bank = AgentBank(RUN, EDGES)
    bank.configure(0, 0.5, [1.0, 1.2, 0.7], 0.0, 2.0, [0.0, 0.01, 0.1])
    bank.free(1, "a", [1.0, 1.1, 1.2])
    bank.clamped(1, "a", [1.3, 0.9, 1.8])
    bank.free(2, "b", [1.0, 1.1, 1.2])
    for i, e in enumerate(EDGES):
        agent = EdgeAgent.from_snapshot(json.loads(json.dumps(bank.snapshot(i))))
        assert_same(agent.snapshot(), bank.snapshot(i))
        reply = ClampedLength(run=RUN, step=2, task="b", edge=e, s=1.25)
        assert_same(agent.handle(reply), bank.handle(reply))


def test_importing_the_agent_loads_no_numpy() -> None:
    code = ("import sys, json\nimport edge_agent, edge_agent.core.agent, edge_agent.bus.node\n"
            "print(json.dumps([m for m in ('numpy', 'edge_agent.bank.arrays') if m in sys.modules]))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_bank_port_trains_like_the_per_edge_reference() -> None:
    """Real physics: the Trainer with one EdgeAgent per edge, and the same steps through
    BankTransport's array calls, give the same L after every step, bit for bit."""
    from physics_server.measure import Physics
    from physics_server.scenes import load_scene
    from supervisor.runtime.bank_port import BankTransport
    from supervisor.runtime.inproc import TrainConfig, build

    scene = load_scene("random", size=300)
    for quantum in (0.0, 0.002):
        cfg = TrainConfig.from_scene(scene, calibrate=False, diagnostics=False, max_steps=50, quantum=quantum)
        reference = build(scene, cfg)
        reference.configure()
        physics = Physics(scene, solver=cfg.solver, ftol=cfg.ftol, noise=cfg.noise, seed=cfg.seed)
        tunable = [int(e) for e in physics.tunable]
        gather = np.asarray(tunable)
        port = BankTransport(cfg.run, tunable)
        net = physics.net
        L = port.configure_all(0, cfg.alpha, net.L[gather], net.L_min[gather], net.L_max[gather], cfg.quantum)
        physics.set_tunable_L(dict(zip(tunable, L.tolist())))
        assert_same(reference.physics.tunable_L.tolist(), physics.tunable_L.tolist())
        tasks = scene.tasks(cfg.task_set)
        for step in range(1, 5):
            record = reference.step()
            task = tasks[(step - 1) % len(tasks)]
            assert record.task == task.name
            free = physics.relax_free(task)
            port.free_all(step, task.name, free.s_measured[gather])
            clamped = physics.relax_clamped(task, free, cfg.eta)
            update = port.clamped_all(step, task.name, clamped.s_measured[gather])
            physics.set_tunable_L(update.reached(tunable))
            assert_same(record.L, physics.tunable_L.tolist(), f"step {step} L")
            assert_same(record.dL_requested, update.dL_requested.tolist(), f"step {step} dL_requested")
            assert_same(record.dL_done, update.dL_done.tolist(), f"step {step} dL_done")
            assert record.saturated == [tunable[i] for i in np.flatnonzero(update.saturated)]


def test_bank_port_fails_like_the_per_edge_path() -> None:
    from edge_agent.errors import RefusedError
    from supervisor.runtime.bank_port import BankTransport
    from supervisor.runtime.inproc import InProcTransport, make_agents

    port, reference = BankTransport(RUN, [3, 5]), InProcTransport(make_agents(RUN, [3, 5]))
    port.configure_all(0, 0.5, [1.0, 1.0], 0.0, 2.0, 0.0)
    msgs = [Configure(run=RUN, step=0, edge=e, alpha=0.5, L=1.0, L_min=0.0, L_max=2.0, quantum=0.0) for e in "35"]
    reference.exchange(msgs)
    with pytest.raises(RefusedError) as mine:
        port.clamped_all(1, "a", np.array([1.0, 1.0]))
    msgs = [ClampedLength(run=RUN, step=1, task="a", edge=e, s=1.0) for e in "35"]
    with pytest.raises(RefusedError) as theirs:
        [r.raise_error() for r in reference.exchange(msgs) if isinstance(r, Refused)]
    assert str(mine.value) == str(theirs.value)
    assert_same(reference.exchange(msgs), port.exchange(msgs))
