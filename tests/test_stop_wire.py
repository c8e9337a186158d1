"""`clnet stop`'s own encoder (supervisor/cli/stop_wire.py) builds the protocol's bytes without
importing the protocol package: its bytes are the protocol's, its run-id rule is the protocol's,
and the stop command's process loads no edge_agent.protocol before its puts."""
from __future__ import annotations

import subprocess
import sys

import pytest

from edge_agent import protocol as p
from supervisor.cli import stop_wire


@pytest.mark.parametrize("kind, cls", [("stop", p.Stop), ("halt", p.Halt)])
@pytest.mark.parametrize("step", [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**62])
@pytest.mark.parametrize("reason", ["", "stopped: by clnet stop", "x" * 31, "x" * 32, "x" * 255, "x" * 256,
                                    "é" * 3000, "x" * 5000])
def test_its_bytes_are_the_protocols(kind, cls, step, reason):
    """Every length class of msgpack's str (fix, 8, 16 bit) and uint (fix, 8 to 64 bit)."""
    ours = stop_wire.control_bytes(kind, "run-1.a_b", step, reason)
    theirs = cls(run="run-1.a_b", step=step, reason=reason[: p.MAX_TEXT_CHARS])
    assert ours == theirs.to_wire()
    assert p.decode(ours, run="run-1.a_b") == theirs
    if kind == "halt":  # and the halt that says who sent it
        signed = p.Halt(run="run-1.a_b", step=step, reason=reason[: p.MAX_TEXT_CHARS], by="clnet stop")
        assert stop_wire.control_bytes(kind, "run-1.a_b", step, reason, by="clnet stop") == signed.to_wire()


def test_long_strings_and_big_ints_are_msgpacks():
    """Beyond what a control message holds: a 2^16-byte string (str 32) and 2^63 - 1 (uint 64)."""
    import msgpack
    fields = {"a": "y" * 70000, "b": 2**63 - 1, "c": "z" * 65535}
    assert stop_wire._map(fields) == msgpack.packb(fields, use_bin_type=True)


def test_its_constants_and_key_are_the_protocols():
    assert (stop_wire.SCHEMA_VERSION, stop_wire.MAX_TEXT_CHARS) == (p.SCHEMA_VERSION, p.MAX_TEXT_CHARS)
    assert stop_wire.control_key("r9") == p.control_key("r9")


@pytest.mark.parametrize("run", ["ok", "a" * 64, "", "a" * 65, "a/b", "a*", "run id", "x$", 3, None])
def test_it_refuses_the_run_ids_the_protocol_refuses(run):
    try:
        p.check_id(run, "RUN")
        protocol_ok = True
    except p.ProtocolError:
        protocol_ok = False
    if protocol_ok:
        assert stop_wire.check_run(run) == run
    else:
        with pytest.raises(stop_wire.BadRunId, match="RUN"):
            stop_wire.check_run(run)


def test_bad_kind_or_step_is_refused():
    with pytest.raises(ValueError, match="kind"):
        stop_wire.control_bytes("configure", "r", 0, "")
    with pytest.raises(ValueError, match="only a halt says by"):
        stop_wire.control_bytes("stop", "r", 0, "", by="me")
    with pytest.raises(ValueError, match="step"):
        stop_wire.control_bytes("stop", "r", -1, "")


def test_the_stop_command_imports_no_protocol_before_its_puts():
    """The command's run() up to the puts, in a fresh interpreter, with a fake session: neither
    the protocol package nor msgpack is loaded when they are made."""
    code = """
import sys
from supervisor.cli import build_parser
from supervisor.cli import cmd_stop
puts = []
class Session:
    def put(self, key, data, **kw):
        puts.append((key, sorted(m for m in sys.modules if m.startswith(("edge_agent.protocol", "msgpack")))))
    def __enter__(self): return self
    def __exit__(self, *a): pass
import zenoh
zenoh.open = lambda conf: Session()
cmd_stop._wait_gone = lambda session, run, wait: set()
args = build_parser("stop").parse_args(["stop", "r1", "--connect", "tcp/127.0.0.1:9", "--wait", "0"])
assert args.run(args) == 0
print(puts)
"""
    out = subprocess.run([sys.executable, "-c", code],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[('clnet/r1/control', []), ('clnet/r1/control', [])]"
