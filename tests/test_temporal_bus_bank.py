"""The temporal rule's agent side without a bus: the vectorised memory of a bank
(edge_agent/bank/temporal.py) against ``TemporalMemory``, property-tested, to the bit; a bank
against one ``EdgeAgent`` per edge on the same messages (replies, repeats, refusals, a lost
tick, a restart from the state mid-period); schema 6's new kinds and fields refused by the
version rules of PROTOCOL.md section 2."""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from edge_agent import protocol as p
from edge_agent.bank.arrays import AgentBank
from edge_agent.bank.temporal import TemporalMemories
from edge_agent.core.agent import EdgeAgent
from edge_agent.core.temporal import TemporalMemory, TemporalParams
from edge_agent.errors import MalformedMessage, WrongVersion
from edge_agent.protocol.packed import pack_batch

RUN = "r"


class Memories(TemporalMemories):
    def __init__(self, n: int) -> None:
        self._init_temporal(n)


params_st = st.builds(
    TemporalParams, tau_s=st.floats(0.5, 1e5), tau_f=st.floats(1e-4, 2.0), tau_K=st.floats(0.05, 50.0),
    theta=st.one_of(st.just(0.0), st.floats(0.0, 0.2)), rate=st.floats(1e-3, 5.0), ticks=st.integers(2, 40))


@settings(max_examples=150, deadline=None)
@given(params=params_st, data=st.data())
def test_the_bank_memory_gives_the_scalar_memory_floats_to_the_bit(params, data):
    n = data.draw(st.integers(1, 6))
    scalar = [TemporalMemory(params) for _ in range(n)]
    bank = Memories(n)
    bank._t_start(np.arange(n), params, np.zeros(n))
    tick = data.draw(st.integers(0, 50))
    for _ in range(data.draw(st.integers(1, 25))):
        s = data.draw(st.lists(st.floats(0.0, 10.0), min_size=n, max_size=n))
        which = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))   # a sample lost by some
        j = np.flatnonzero(which)
        want = [scalar[i].sample(tick, s[i]) for i in j.tolist()]
        got = bank._t_sample(j, np.full(j.size, tick, np.int64), np.array(s)[j])
        assert got.tolist() == want
        assert bank._t_u.tolist() == [m.u for m in scalar]
        assert bank._t_lost.tolist() == [m.lost for m in scalar]
        tick += data.draw(st.integers(1, 3))


PARAMS = dict(rule="temporal", tau_s=50.0, tau_f=0.05, tau_K=1.0, theta=1e-3, rate=0.4, ticks=5)
EDGES = [str(i) for i in range(5)]


def _configure(edge: str, i: int, **over) -> p.Configure:
    values = dict(run=RUN, step=0, edge=edge, alpha=0.4, L=1.0 + 0.01 * i, L_min=0.5, L_max=1.5, quantum=0.0,
                  id="c", **PARAMS)
    return p.Configure(**{**values, **over})


def _samples(tick: int, rng: np.random.Generator) -> list[p.Sample]:
    jump = 0.05 if tick % PARAMS["ticks"] == 1 else 0.0   # the clamped end of each period
    return [p.Sample(run=RUN, step=0, task="t", edge=e, tick=tick, s=float(1 + jump + rng.normal(0, 0.003)),
                     id=f"tick.{tick}") for e in EDGES]


@pytest.mark.parametrize("quantum", [0.0, 0.004])
def test_a_bank_answers_a_sample_stream_as_one_agent_per_edge_does(quantum):
    rng = np.random.default_rng(5)
    agents = {e: EdgeAgent(RUN, e) for e in EDGES}
    bank = AgentBank(RUN, EDGES)
    configs = [_configure(e, i, quantum=quantum) for i, e in enumerate(EDGES)]
    assert bank.handle_packed(pack_batch(RUN, 0, configs)).items == tuple(agents[c.edge].handle(c) for c in configs)
    asked = []
    for tick in range(30):
        if tick == 13:
            continue   # lost by every edge: integrated over
        if tick == 16:   # the configure round again (a re-send): a repeat, the memory kept
            again = bank.handle_packed(pack_batch(RUN, 0, configs)).items
            assert again == tuple(agents[c.edge].handle(c) for c in configs)
        msgs = _samples(tick, rng)
        want = tuple(agents[m.edge].handle(m) for m in msgs)
        got = bank.handle_packed(pack_batch(RUN, 0, msgs)).items
        assert got == want
        assert bank.handle_packed(pack_batch(RUN, 0, msgs)).items == got   # a repeat: the same replies
        assert bank.handle(msgs[2]) == want[2]
        asked += [r.dL for r in got]
    assert any(dL != 0 for dL in asked)
    assert [bank.position(i) for i in range(len(EDGES))] != [c.L for c in configs]   # the turnbuckles moved
    for i, e in enumerate(EDGES):
        assert bank.snapshot(i)["temporal"] == agents[e].snapshot()["temporal"]
        assert bank.snapshot(i)["temporal"]["memory"]["lost"] == 1


def test_refusals_of_a_sample_are_the_agents():
    agent, bank = EdgeAgent(RUN, "0"), AgentBank(RUN, ["0"])

    def sample(tick: int) -> p.Sample:
        return p.Sample(run=RUN, step=2, task="t", edge="0", tick=tick, s=1.0)
    contrastive = _configure("0", 0, rule="contrastive", **{k: None for k in p.TEMPORAL_FIELDS})
    cases = [sample(4),                                  # before configure
             contrastive, sample(4),                     # a contrastive edge
             _configure("0", 0, step=1, ticks=1),        # a schedule out of range
             _configure("0", 0, step=2), sample(4), sample(3),   # a stale tick
             p.FreeLength(run=RUN, step=3, task="t", edge="0", s=1.0)]   # no phase for a temporal edge
    reasons = []
    for msg in cases:
        want, got = agent.handle(msg), bank.handle(msg)
        assert got == want, msg
        reasons.append(want.reason if isinstance(want, p.Refused) else want.KIND)
    assert reasons == ["not_configured", "configured", "unexpected_kind", "bad_value", "configured", "sampled",
                       "stale_step", "unexpected_kind"]


def test_an_agent_and_a_bank_restarted_mid_period_go_on_as_if_uninterrupted(tmp_path):
    from edge_agent.bank.host import BankHost
    rng = np.random.default_rng(9)
    stream = [_samples(t, rng) for t in range(20)]
    whole = EdgeAgent(RUN, "0")
    whole.handle(_configure("0", 0))
    restarted = EdgeAgent(RUN, "0")
    restarted.handle(_configure("0", 0))
    host = BankHost(RUN, EDGES, tmp_path)   # the bank's own state file, saved before each reply
    host.handle_batch(pack_batch(RUN, 0, [_configure(e, i) for i, e in enumerate(EDGES)]))
    for tick, msgs in enumerate(stream):
        if tick == 7:   # mid-period (index 2): from the state a host writes before each reply
            restarted = EdgeAgent.from_snapshot(msgpack.unpackb(msgpack.packb(restarted.snapshot())))
            host.close()
            host = BankHost(RUN, EDGES, tmp_path)
            assert host.bank._t_tick.tolist() == [6] * len(EDGES)
        want = whole.handle(msgs[0])
        assert restarted.handle(msgs[0]) == want
        assert host.handle_batch(pack_batch(RUN, 0, msgs))[0].items[0] == want
    host.close()


def test_schema_6_kinds_and_fields_are_refused_by_the_versions_before_it():
    sample = p.Sample(run=RUN, step=0, task="t", edge="0", tick=1, s=1.0).to_map()
    sampled = p.Sampled(run=RUN, step=0, task="t", edge="0", tick=1, L=1.0, dL=0.0).to_map()
    configure = _configure("0", 0).to_map()
    relax = p.RelaxRequest(run=RUN, step=0, task="t", phase="free", eta=1.0, ftol=1e-9, method="auto",
                           options={"tick": 3, "deliver": True}).to_map()
    assert p.SCHEMA_VERSION >= 6 and 6 in p.READ_VERSIONS
    for m in (sample, sampled, configure, relax):
        assert p.decode(msgpack.packb(m), run=RUN).to_map() == m
        for old in (5, 4, 3):
            with pytest.raises(WrongVersion, match="schema version 6"):
                p.decode(msgpack.packb({**m, "v": old}), run=RUN)
    plain = _configure("0", 0, rule="contrastive", **{k: None for k in p.TEMPORAL_FIELDS}).to_map()
    assert "rule" not in plain and p.decode(msgpack.packb({**plain, "v": 4}), run=RUN).rule == "contrastive"


@pytest.mark.parametrize("fields, words", [
    (dict(ticks=None), "lacks ticks"),
    (dict(rule="contrastive"), "carries temporal fields"),
    (dict(dof="k", l=0.1, k=1.0, k_min=0.5, k_max=2.0, k_quantum=0.0, alpha_k=0.1), "learns L only"),
])
def test_a_configure_of_the_temporal_rule_is_whole_or_malformed(fields, words):
    with pytest.raises(MalformedMessage, match=words):
        _configure("0", 0, **fields)
    assert math.isfinite(_configure("0", 0).theta)
