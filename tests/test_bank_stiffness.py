"""AgentBank learning stiffness (dof "k" and "both") against one EdgeAgent per edge, bit for bit:
random message sequences (configure with dof L/k/both, random k ranges, quanta, alpha_k, l and
slack, duplicates, stale steps, refusals, range ends, overflowing updates), the vectorised
phase calls with stiffness arrays, and the packed path; every reply and the full state
(``snapshot``, which ``EdgeAgent.from_snapshot`` takes over) compared after each message."""
from __future__ import annotations

import math
import os
import random
from dataclasses import replace
from typing import Optional

import msgpack
import numpy as np
import pytest

from edge_agent import protocol as p
from edge_agent.core.agent import EdgeAgent, handle_batch
from edge_agent.bank.arrays import AgentBank
from edge_agent.errors import MalformedMessage
from edge_agent.protocol.packed import pack_batch

from test_bank import (SPECIAL_ALPHA, SPECIAL_Q, SPECIAL_S, _grid_is_sane, assert_same, assert_states_same,
                       without_move_journal,
                       outcome, rid)

try:
    from hypothesis import HealthCheck, given, settings, strategies as st
except ImportError:
    st = None

RUN = "r1"
EDGES = ("0", "1", "2")
EXAMPLES = int(os.environ.get("CLNET_BANK_EXAMPLES", "600"))
SPECIAL_KQ = [0.0, -0.0, 0.01, 0.1, 1 / 3, 0.7, 1e-15, 5e-324]
SPECIAL_ALPHA_K = [0.0, 0.5, 2.0, 10.0, 1e300]


def kconfigure_msg(edge: str, step: int, alpha: float, lo: float, width: float, frac: float, q: float,
                   dof: str, l: Optional[float], slack: bool, k_lo: float, k_width: float, k_frac: float,
                   k_q: float, alpha_k: float, spoil: int) -> p.Configure:
    hi, L = lo + width, lo + frac * width
    if not _grid_is_sane(L, lo, hi, q):
        q = 0.0
    if dof == "L":
        return p.Configure(run=RUN, step=step, edge=edge, alpha=alpha, L=L, L_min=lo, L_max=hi, quantum=q,
                           id=rid(step), l=l, slack=slack)
    k_hi, k = k_lo + k_width, k_lo + k_frac * k_width
    l = 0.5 if l is None else l
    if spoil == 1:
        k_lo, k_hi = k_hi, k_lo
    elif spoil == 2:
        k = k_hi + 1.0
    elif spoil == 3:
        k_lo = 0.0
    elif spoil == 4:
        k_q = -0.1
    elif spoil == 5:
        alpha_k = -0.5
    elif spoil == 6:
        l = -1.0
    if not _grid_is_sane(k, k_lo, k_hi, k_q):
        k_q = 0.0
    return p.Configure(run=RUN, step=step, edge=edge, alpha=alpha, L=L, L_min=lo, L_max=hi, quantum=q,
                       id=rid(step), dof=dof, l=l, slack=slack, k=k, k_min=k_lo, k_max=k_hi, k_quantum=k_q,
                       alpha_k=alpha_k)


def expand(op: tuple, edge: str, sent: list, completed: int) -> list:
    if op[0] == "repeat":
        if not sent:
            return []
        again = sent[-1 - op[2] % len(sent)]
        return [replace(again, id="other.id") if op[2] % 3 == 2 else again]
    if op[0] == "configure":
        return [kconfigure_msg(edge, *op[2:])]
    if op[0] == "cycle":
        gap, task, other_task, other_step, s_free, s_clamped = op[2:]
        step = completed + gap
        return [p.FreeLength(run=RUN, step=step, task=task, edge=edge, s=s_free, id=rid(step)),
                p.ClampedLength(run=RUN, step=step + other_step, task=other_task, edge=edge, s=s_clamped,
                                id=rid(step + 1))]
    kind, step, task, s = op[0], *op[2:]
    cls = p.FreeLength if kind == "free" else p.ClampedLength
    return [cls(run=RUN, step=step, task=task, edge=edge, s=s, id=rid(step))]


def run_messages(ops: list[tuple]) -> int:
    agents = {e: EdgeAgent(RUN, e) for e in EDGES}
    bank = AgentBank(RUN, EDGES)
    sent: dict[str, list] = {e: [] for e in EDGES}
    for n, op in enumerate(ops):
        edge = EDGES[op[1]]
        for message in expand(op, edge, sent[edge], agents[edge].completed_step):
            sent[edge].append(message)
            mine, theirs = outcome(lambda: bank.handle(message)), outcome(lambda: agents[edge].handle(message))
            assert_same(theirs, mine, f"{message!r} ->")
            assert_states_same(agents, bank)
            for i, e in enumerate(EDGES):
                assert_same(agents[e].k, bank.stiffness(i), f"edge {e} k")
        if n % 7 == 6:   # the bank's snapshots restore as agents; the whole bank resumes exactly
            for i, e in enumerate(EDGES):
                back = EdgeAgent.from_snapshot(bank.snapshot(i))
                assert_same(without_move_journal(agents[e].snapshot()), back.snapshot(), f"edge {e} restored")
            snap = msgpack.unpackb(msgpack.packb(bank.snapshot_all(), use_bin_type=True), raw=False)
            bank = AgentBank.from_snapshot_all(snap)
            assert_states_same(agents, bank)
    return len(ops)


def random_configure(rng: random.Random, edge: int, step: int) -> tuple:
    dof = rng.choice(["L", "k", "both", "both", "k"])
    return ("configure", edge, step, rng.choice(SPECIAL_ALPHA[:6]), rng.choice([0.0, 0.5, 1.0]),
            rng.choice([1.0, 2.0, 1e-9]), rng.choice([0.0, 0.5, 1.0, 0.25]), rng.choice(SPECIAL_Q[:7]), dof,
            rng.choice([None, 0.0, 0.5, 1.0, 2.5]), rng.random() < 0.4, rng.choice([1e-3, 0.5, 1.0, 2.0]),
            rng.choice([0.5, 1.0, 4.0, 1e-9]), rng.choice([0.0, 0.5, 1.0, 0.3]), rng.choice(SPECIAL_KQ),
            rng.choice(SPECIAL_ALPHA_K), rng.choices([0, 1, 2, 3, 4, 5, 6], [20, 1, 1, 1, 1, 1, 1])[0])


def random_ops(rng: random.Random, n: int) -> list[tuple]:
    ops = []
    for _ in range(n):
        edge, step, task = rng.randrange(len(EDGES)), rng.randrange(8), rng.choice("ab")
        kind = rng.choices(["configure", "free", "clamped", "repeat", "cycle"], [4, 1, 1, 3, 7])[0]
        s = lambda: rng.choice(SPECIAL_S) if rng.random() < 0.2 else rng.uniform(0, 4)  # noqa: E731
        if kind == "configure":
            ops.append(random_configure(rng, edge, step))
        elif kind == "repeat":
            ops.append((kind, edge, rng.randrange(4)))
        elif kind == "cycle":
            ops.append((kind, edge, rng.choice([0, 1, 1, 1, 2]), task, rng.choice("aab"), rng.choice([0, 0, 0, 1]),
                        s(), s()))
        else:
            ops.append((kind, edge, step, task, s()))
    return ops


def test_stiffness_messages_seeded_random() -> None:
    for seed in range(80):
        run_messages(random_ops(random.Random(seed), 50))


def test_stiffness_special_cases() -> None:
    """Overflowing k rules (nan for "k": refused, nothing changed; for "both": L moved, no reply
    can carry it), range ends, a k grid finer than int64 (the scalar spring), an L-only edge
    after k (the cached actuated reply keeps its k)."""
    base = (0, 0.5, 0.0, 2.0, 0.5, 0.0)
    ops = [("configure", 0, *base, "k", 0.5, False, 0.5, 1.0, 0.5, 0.0, 0.0, 0),    # alpha_k 0: 0 * inf = nan
           ("cycle", 0, 1, "a", "a", 0, 1.0, 1e308), ("repeat", 0, 0),
           ("configure", 1, *base, "both", 0.5, False, 0.5, 1.0, 0.5, 0.0, 0.0, 0),
           ("cycle", 1, 1, "a", "a", 0, 1.0, 1e308), ("repeat", 1, 0),
           ("configure", 2, *base, "both", 0.5, True, 0.5, 1.0, 0.5, 1e-17, 1e300, 0),   # scalar spring
           ("cycle", 2, 1, "a", "a", 0, 1.0, 1.5), ("cycle", 2, 1, "a", "a", 0, 1.5, 0.2),
           ("configure", 2, *base, "L", None, False, 0.5, 1.0, 0.5, 0.0, 0.0, 0), ("repeat", 2, 3),
           ("configure", 0, *base, "k", 0.5, False, 0.5, 1.0, 0.5, 0.1, 3.0, 0),
           ("cycle", 0, 1, "a", "a", 0, 1.0, 1.7), ("cycle", 0, 1, "a", "a", 0, 1.7, 0.1)]
    assert run_messages(ops) == len(ops)


if st is not None:
    @settings(max_examples=EXAMPLES, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.integers(0, 2**32 - 1), st.integers(1, 50))
    def test_stiffness_messages_property(seed: int, n: int) -> None:
        run_messages(random_ops(random.Random(seed), n))


# ---------------------------------------------------------------- the vectorised phase calls
K_NAMES = ["k", "dk_requested", "dk_done", "k_saturated"]


def assert_phase(bank: AgentBank, about: str, step: int, theirs: list, result, names: list[str]) -> None:
    for i, (how, reply) in enumerate(theirs):
        if how == "raised":   # an Actuated that cannot carry an infinite (nan) request
            assert reply[0] is MalformedMessage and i not in result.refusals
            assert not math.isfinite(result.dL_requested[i]) or not math.isfinite(result.dk_requested[i])
        elif isinstance(reply, p.Refused):
            assert_same(reply, bank.refused(i, about, step, result.refusals[i]), f"edge {i}")
        else:
            assert i not in result.refusals
            has_k = getattr(reply, "k", None) is not None
            for name in names + (K_NAMES if has_k and about != "configure" else ["k"] if has_k else []):
                value = getattr(result, name)[i]
                assert_same(getattr(reply, name), bool(value) if value.dtype == bool else float(value),
                            f"edge {i} {about}.{name}")
            if not has_k and getattr(result, "k", None) is not None:
                assert np.isnan(result.k[i])


def run_phases(rng: random.Random, n_edges: int, n_calls: int) -> None:
    edges = tuple(str(i) for i in range(n_edges))
    agents, bank = {e: EdgeAgent(RUN, e) for e in edges}, AgentBank(RUN, edges)
    for _ in range(n_calls):
        kind = rng.choices(["configure", "free", "clamped"], [1, 4, 4])[0]
        step = rng.randrange(8)
        if kind == "configure":
            dof = [rng.choice(["L", "k", "both"]) for _ in edges]
            lo = np.array([rng.choice([0.0, 0.5]) for _ in edges])
            hi = lo + np.array([rng.choice([1.0, 2.0]) for _ in edges])
            L = lo + (hi - lo) * rng.random()
            q = np.array([rng.choice([0.0, 0.01, 0.1]) for _ in edges])
            k_lo = np.array([rng.choice([0.5, 1.0]) for _ in edges])
            k_hi = k_lo + np.array([rng.choice([0.5, 3.0]) for _ in edges])
            k = k_lo + (k_hi - k_lo) * rng.random()
            if rng.random() < 0.3:
                k[rng.randrange(n_edges)] = 100.0   # one bad value
            l = np.array([rng.choice([0.0, 0.5, 1.0]) for _ in edges])
            slack = np.array([rng.random() < 0.5 for _ in edges])
            kq = np.array([rng.choice([0.0, 0.01, 1 / 3]) for _ in edges])
            ak, alpha = rng.choice([0.5, 2.0]), rng.choice([0.0, 0.5, 1.0])

            def msg(i: int, e: str) -> p.Configure:
                fields = {} if dof[i] == "L" else dict(
                    dof=dof[i], l=float(l[i]), slack=bool(slack[i]), k=float(k[i]), k_min=float(k_lo[i]),
                    k_max=float(k_hi[i]), k_quantum=float(kq[i]), alpha_k=ak)
                return p.Configure(run=RUN, step=step, edge=e, alpha=alpha, L=float(L[i]), L_min=float(lo[i]),
                                   L_max=float(hi[i]), quantum=float(q[i]), **fields)
            theirs = [outcome(lambda: agents[e].handle(msg(i, e))) for i, e in enumerate(edges)]
            got = bank.configure(step, alpha, L, lo, hi, q, dof=dof, l=l, slack=slack, k=k, k_min=k_lo,
                                 k_max=k_hi, k_quantum=kq, alpha_k=ak)
            assert_phase(bank, kind, step, theirs, got, ["L"])
        else:
            task = rng.choice("ab")
            s = np.array([rng.choice(SPECIAL_S) if rng.random() < 0.1 else rng.uniform(0, 3) for _ in edges])
            cls = p.FreeLength if kind == "free" else p.ClampedLength
            theirs = [outcome(lambda: agents[e].handle(cls(run=RUN, step=step, task=task, edge=e, s=float(s[i]))))
                      for i, e in enumerate(edges)]
            if kind == "free":
                assert_phase(bank, kind, step, theirs, bank.free(step, task, s), ["s"])
            else:
                assert_phase(bank, kind, step, theirs, bank.clamped(step, task, s),
                             ["L", "dL_requested", "dL_done", "saturated"])
        assert_states_same(agents, bank)
        assert_same([agents[e].k for e in edges], [bank.stiffness(i) for i in range(n_edges)])


def test_stiffness_phases_seeded_random() -> None:
    for seed in range(40):
        run_phases(random.Random(seed), 6, 30)


if st is not None:
    @settings(max_examples=EXAMPLES // 3, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
    @given(st.integers(0, 2**32 - 1), st.integers(1, 8), st.integers(1, 40))
    def test_stiffness_phases_property(seed: int, n_edges: int, n_calls: int) -> None:
        run_phases(random.Random(seed), n_edges, n_calls)


def test_vectorised_configure_needs_the_stiffness_values() -> None:
    bank = AgentBank(RUN, EDGES)
    with pytest.raises(MalformedMessage, match="lacks"):
        bank.configure(0, 0.5, 1.0, 0.0, 2.0, 0.0, dof="both", l=0.5, k=1.0, k_min=0.5, k_max=2.0, alpha_k=1.0)
    with pytest.raises(MalformedMessage, match="dof"):
        bank.configure(0, 0.5, 1.0, 0.0, 2.0, 0.0, dof="x")
    assert not bank.configured.any()


# ---------------------------------------------------------------- packed batches
PACKED_EDGES = tuple(str(i) for i in range(8))


def packed_round(agents: dict, bank: AgentBank, at: int, items: list, where: str) -> tuple:
    """One batch to the agents (item by item) and, packed over the wire, to the bank: the same
    replies (or the same exception) and the same state after; the agents' outcome."""
    batch = p.Batch(run=RUN, step=at, items=tuple(items))
    want = outcome(lambda: handle_batch(agents, batch))
    wire = pack_batch(RUN, at, items).to_wire()
    got = outcome(lambda: p.decode(bank.handle_packed(p.decode(wire, run=RUN, max_bytes=p.MAX_BULK_BYTES))
                                   .to_wire(), run=RUN, max_bytes=p.MAX_BULK_BYTES))
    if want[0] == "raised":
        assert got[0] == "raised" and got[1][0] is want[1][0], where
    else:
        assert_same(list(got[1].items), list(want[1].items), where)
    assert_states_same(agents, bank)
    return want


@pytest.mark.parametrize("seed", range(40))
def test_packed_stiffness_replies_bit_for_bit(seed: int) -> None:
    rng = random.Random(seed)
    agents = {e: EdgeAgent(RUN, e) for e in PACKED_EDGES}
    bank = AgentBank(RUN, PACKED_EDGES)
    for n, e in enumerate(PACKED_EDGES):
        op = random_configure(rng, n % 3, 0)
        msg = kconfigure_msg(e, 0, *op[3:-1], 0)
        assert_same(outcome(lambda: agents[e].handle(msg)), outcome(lambda: bank.handle(msg)))
    step, last = 1, None
    for n in range(30):
        if last is not None and rng.random() < 0.2:
            at, items = last
        else:
            kind = rng.choice(["free", "clamped"])
            at = rng.choice([step, step, step - 1, step + 1])
            edges = list(PACKED_EDGES) if rng.random() < 0.4 else rng.sample(PACKED_EDGES, rng.randint(1, 8))
            s = {e: rng.choice(SPECIAL_S[:6] + [rng.uniform(0.5, 2.0)] * 4) for e in edges}
            items = p.length_messages(RUN, at, rng.choice("tu"), kind, s, rng.choice(["", f"k.{at}.{kind}"]))
        last = (at, items)
        want = packed_round(agents, bank, at, items, f"round {n}")
        if rng.random() < 0.2:
            snap = msgpack.unpackb(msgpack.packb(bank.snapshot_all(), use_bin_type=True), raw=False)
            bank = AgentBank.from_snapshot_all(snap)
            assert_states_same(agents, bank)
        if want[0] == "reply" and any(isinstance(r, p.Actuated) for r in want[1].items) and rng.random() < 0.5:
            step += 1


@pytest.mark.parametrize("seed", range(40))
def test_packed_configure_rounds_bit_for_bit(seed: int) -> None:
    """A configure round sent as one packed batch (the supervisor's to a group) takes the
    bank's vectorised path: the same replies as one EdgeAgent per edge, item by item, with
    dof L/k/both, spoilt ranges, repeats, rounds at stale or busy steps, edges it lacks."""
    rng = random.Random(1000 + seed)
    agents = {e: EdgeAgent(RUN, e) for e in PACKED_EDGES}
    bank = AgentBank(RUN, PACKED_EDGES)
    step, last = 0, None
    for n in range(24):
        kind = rng.choices(["configure", "free", "clamped", "repeat"], [3, 2, 2, 1])[0]
        if kind == "repeat" and last is not None:
            at, items = last
        elif kind == "configure":
            at = rng.choice([step, step, step + 1, max(0, step - 1)])
            edges = list(PACKED_EDGES) if rng.random() < 0.5 else rng.sample(PACKED_EDGES, rng.randint(1, 8))
            items = [kconfigure_msg(e, at, *random_configure(rng, 0, at)[3:]) for e in edges]
            if rng.random() < 0.1:  # an edge this bank does not serve: wrong_edge, and the item path
                items.append(replace(items[0], edge="99"))
        else:
            at = rng.choice([step, step, step + 1])
            edges = list(PACKED_EDGES) if rng.random() < 0.6 else rng.sample(PACKED_EDGES, rng.randint(1, 8))
            s = {e: rng.uniform(0.5, 2.0) for e in edges}
            items = p.length_messages(RUN, at, "t", "free" if kind != "clamped" else "clamped", s, f"k.{at}.{kind}")
        last = (at, items)
        want = packed_round(agents, bank, at, items, f"round {n}")
        if want[0] == "reply" and any(isinstance(r, p.Actuated) for r in want[1].items):
            step += 1
