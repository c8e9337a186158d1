"""AgentBank.handle_packed against one EdgeAgent per edge fed the batch it means, bit for bit;
and the bank's whole-bank snapshot (a group host's one state file) resuming exactly."""
from __future__ import annotations

import random

import pytest

from edge_agent import protocol as p
from edge_agent.core.agent import EdgeAgent, handle_batch
from edge_agent.bank.arrays import AgentBank
from edge_agent.bank.state_file import BankStateFile
from edge_agent.errors import AgentStateError
from edge_agent.protocol.packed import PackedBatch, lengths_part, pack_batch

from test_bank import SPECIAL_S, assert_same, assert_states_same

RUN = "r1"
EDGES = tuple(str(i) for i in range(8))


def configured(seed: int) -> tuple[dict[str, EdgeAgent], AgentBank]:
    rng = random.Random(seed)
    agents = {e: EdgeAgent(RUN, e) for e in EDGES}
    bank = AgentBank(RUN, EDGES)
    for e in EDGES:
        lo = rng.choice([0.0, 0.5])
        msg = p.Configure(run=RUN, step=0, edge=e, alpha=rng.choice([0.0, 0.5, 2.0]), L=lo + 0.4, L_min=lo,
                          L_max=lo + rng.choice([0.5, 1.0]), quantum=rng.choice([0.0, 0.01, 0.3]), id="c.0")
        assert_same(agents[e].handle(msg), bank.handle(msg))
    return agents, bank


def random_round(rng: random.Random, step: int) -> tuple[int, list[p.Message]]:
    kind = rng.choice(["free", "clamped"])
    at = rng.choice([step, step, step - 1, step + 1])
    edges = rng.sample(EDGES, rng.randint(1, len(EDGES)))
    if rng.random() < 0.3:
        edges = list(EDGES)   # the whole bank in order: the view path
    if rng.random() < 0.1:
        edges.append("stranger")   # not served here: wrong_edge
    task, rid = rng.choice(["t", "u"]), rng.choice(["", f"k.{at}.{kind}"])
    s = {e: rng.choice(SPECIAL_S[:6] + [rng.uniform(0.5, 2.0)] * 4) for e in edges}
    return at, p.length_messages(RUN, at, task, kind, s, rid)


@pytest.mark.parametrize("seed", range(40))
def test_packed_batches_get_the_agents_replies_bit_for_bit(seed: int, tmp_path) -> None:
    rng = random.Random(seed)
    agents, bank = configured(seed)
    state = BankStateFile(tmp_path / "bank")
    step, last = 1, None
    for n in range(30):
        if last is not None and rng.random() < 0.2:
            at, items = last   # the same batch again: duplicates
        else:
            at, items = random_round(rng, step)
        last = (at, items)
        want = handle_batch(agents, p.Batch(run=RUN, step=at, items=tuple(items)))
        wire = pack_batch(RUN, at, items).to_wire()
        got = bank.handle_packed(p.decode(wire, run=RUN, max_bytes=p.MAX_BULK_BYTES))
        back = p.decode(got.to_wire(), run=RUN, max_bytes=p.MAX_BULK_BYTES)
        assert_same(list(back.items), list(want.items), f"round {n}")
        assert_states_same(agents, bank)
        state.save(*bank.snapshot_parts())   # as BankHost does after each batch (written in place)
        if rng.random() < 0.2:   # a host restarted from its one state file goes on the same
            state.close()
            state = BankStateFile(tmp_path / "bank")
            bank = AgentBank.from_snapshot_all(state.load())
            assert_states_same(agents, bank)
        if any(isinstance(r, p.Actuated) for r in want.items) and rng.random() < 0.5:
            step += 1


def test_a_phase_of_the_whole_bank_is_one_part_of_replies() -> None:
    agents, bank = configured(1)
    lengths = lengths_part("free", "t", list(EDGES), [1.0] * len(EDGES), "k.1.free")
    reply = bank.handle_packed(PackedBatch(run=RUN, step=1, parts=(lengths,)))
    assert [(pt.kind, pt.n) for pt in reply.parts] == [("free_ack", len(EDGES))]
    assert reply.parts[0].columns["s"].encoding == "f8" and reply.parts[0].columns["re"].payload == "k.1.free"


def test_a_bank_snapshot_of_another_shape_is_refused() -> None:
    _, bank = configured(2)
    snap = bank.snapshot_all()
    snap["arrays"]["_pos"][1] = snap["arrays"]["_pos"][1][:-8]
    with pytest.raises(AgentStateError, match="_pos"):
        AgentBank.from_snapshot_all(snap)
    with pytest.raises(AgentStateError, match="format"):
        AgentBank.from_snapshot_all({**bank.snapshot_all(), "format": "clnet.edge_agent/2"})
