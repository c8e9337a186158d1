"""The numpy side's float64 packer gives the protocol's bytes (the agent's reader is the truth)."""
from __future__ import annotations

import math

import numpy as np

from edge_agent import protocol as p
from physics_server.wire_arrays import pack_f64, unpack_f64

AWKWARD = [0.0, -0.0, 1.5, -2.25e-308, 5e-324, math.inf, -math.inf, 1.7976931348623157e308]


def test_pack_gives_the_protocols_bytes() -> None:
    assert pack_f64(np.array(AWKWARD)) == p.pack_f64(AWKWARD)
    assert pack_f64(AWKWARD) == p.pack_f64(AWKWARD)
    grid = np.arange(6, dtype=float).reshape(2, 3)
    assert pack_f64(grid) == p.pack_f64(grid.reshape(-1).tolist())
    assert pack_f64(grid.T) == p.pack_f64(grid.T.reshape(-1).tolist())  # a non-contiguous view
    assert pack_f64(np.array([1, 2], dtype=np.int32)) == p.pack_f64([1.0, 2.0])
    assert pack_f64([]) == b""


def test_unpack_reads_the_protocols_bytes_into_a_writable_copy() -> None:
    data = p.pack_f64(AWKWARD)
    out = unpack_f64(data)
    assert out.dtype == np.float64 and out.flags.writeable
    assert [math.copysign(1, v) for v in out] == [math.copysign(1, v) for v in AWKWARD]
    assert out.tolist() == list(p.unpack_f64(data))
    nan = unpack_f64(p.pack_f64([math.nan]))
    assert math.isnan(nan[0])
