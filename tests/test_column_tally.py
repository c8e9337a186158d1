"""ColumnTally (the bus barrier by columns) counts what protocol.ReplyTally counts, reply for
reply, whether the replies come alone, in a batch or packed."""
from __future__ import annotations

import random

import numpy as np
import pytest

from edge_agent import protocol as p
from edge_agent.protocol.packed import pack_batch
from supervisor.runtime.column_tally import ColumnTally

RUN = "r1"
IDS = [str(i) for i in range(12)]
INDEX = {e: i for i, e in enumerate(IDS)}


def replies(rng: random.Random, kind: str, step: int, s: dict, rid: str) -> list[p.Message]:
    """Right answers, and the wrong ones a barrier must not count."""
    out = []
    for e in rng.sample(IDS + ["stranger"], 9):
        task, re, at = "t", rid, step
        roll = rng.random()
        if roll < 0.1:
            re = "someone.else"
        elif roll < 0.15:
            task = "u"
        elif roll < 0.2:
            at = step - 1
        if rng.random() < 0.15:
            out.append(p.Refused(run=RUN, step=at, edge=e, about=rng.choice([kind, "configure"]),
                                 reason=p.Reason.STALE_STEP, text="x", re=re))
        elif kind == "free":
            echo = s.get(e, 1.0) if rng.random() > 0.1 else 9.5
            out.append(p.FreeAck(run=RUN, step=at, task=task, edge=e, s=echo, re=re))
        else:
            out.append(p.Actuated(run=RUN, step=at, task=task, edge=e, L=rng.random(), dL_requested=-0.0,
                                  dL_done=rng.random(), saturated=rng.random() < 0.5, re=re))
    return out


@pytest.mark.parametrize("seed", range(30))
@pytest.mark.parametrize("kind", ["free", "clamped"])
def test_column_tally_counts_what_reply_tally_counts(seed: int, kind: str) -> None:
    rng = random.Random(seed)
    step, rid = 4, f"k.4.{kind}"
    s = {e: rng.choice([0.0, -0.0, 1.5, rng.random()]) for e in IDS}
    ref = p.ReplyTally(p.length_messages(RUN, step, "t", kind, s, rid))
    col = ColumnTally(RUN, step, kind, "t", IDS, INDEX, np.array([s[e] for e in IDS]), rid)
    for _ in range(4):   # payloads: some alone, some batched, some packed
        items = replies(rng, kind, step, s, rid)
        by_step: dict[int, list] = {}
        for m in items:
            by_step.setdefault(m.step, []).append(m)
        for at, group in by_step.items():
            want = [ref.add(m) for m in group]
            how = rng.choice(["alone", "batch", "packed"])
            if how == "alone":
                got = [col.add(m) for m in group]
                assert got == want
            else:
                payload = pack_batch(RUN, at, group) if how == "packed" else p.Batch(run=RUN, step=at, items=tuple(group))
                assert col.add(payload) == any(want)
    assert col.missing == ref.missing
    assert sorted(col.refusals) == sorted(ref.refusals) and col.refusals == ref.refusals
    assert sorted(IDS[i] for i in col.replies) == sorted(ref.replies)
    assert [(r.edge, r.re) for r in col.foreign] == [(r.edge, r.re) for r in ref.foreign]
    for e, reply in ref.replies.items():
        i = INDEX[e]
        if kind == "clamped":
            assert (col.L[i], col.dL_done[i], bool(col.saturated[i])) == (reply.L, reply.dL_done, reply.saturated)
            assert str(col.dL_requested[i]) == str(reply.dL_requested)   # -0.0 kept
    assert col.request("3") == ref.request("3")
    assert col.summary() == ref.summary()
