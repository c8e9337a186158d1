"""Both physics ports satisfy PhysicsPort (same methods, same parameters), both transports
Transport; the bus port builds real dataclasses, not stand-ins."""
import inspect

import pytest

from physics_server.measure import Physics
from supervisor.runtime import bus, ports
from supervisor.runtime.inproc import InProcTransport


def members(proto) -> dict:
    """The Protocol's own methods and properties, by name."""
    out = {}
    for name, value in vars(proto).items():
        if name.startswith("_"):
            continue
        if callable(value) or isinstance(value, property):
            out[name] = value
    return out


def parameters(fn) -> list[tuple[str, object]]:
    return [(p.name, p.default) for p in inspect.signature(fn).parameters.values() if p.name != "self"]


@pytest.mark.parametrize("impl", [Physics, bus.RemotePhysics], ids=["in-process", "bus"])
def test_physics_ports_match_the_protocol(impl):
    for name, member in members(ports.PhysicsPort).items():
        got = inspect.getattr_static(impl, name, None)
        assert got is not None, f"{impl.__name__} lacks {name}"
        if isinstance(member, property):
            assert isinstance(got, property), f"{impl.__name__}.{name} must be a property"
            assert (member.fset is None) or got.fset is not None, f"{impl.__name__}.{name} must be settable"
            continue
        fn = got.__func__ if isinstance(got, staticmethod) else got
        want = parameters(member)
        have = parameters(fn)
        assert have[:len(want)] == want, f"{impl.__name__}.{name}{have} differs from the port's {want}"
        extra = have[len(want):]  # an implementation may take more, if the port's callers need not give it
        assert all(default is not inspect.Parameter.empty for _, default in extra), (name, extra)
    init = inspect.getsource(impl.__init__)
    for attr in ports.PhysicsPort.__annotations__:
        declared = isinstance(inspect.getattr_static(impl, attr, None), property)
        assert declared or f"self.{attr} = " in init, f"{impl.__name__} does not set {attr}"


def test_every_port_method_is_used_by_the_trainer_or_evaluate():
    """The port says no more than the learning loop needs (no dead surface)."""
    import supervisor.runtime.inproc as inproc
    source = inspect.getsource(inproc)
    for name in members(ports.PhysicsPort):
        assert f".{name}" in source, f"PhysicsPort.{name} is not used by the in-process loop"


def test_transports_match_the_protocol():
    for impl in (InProcTransport, bus.BusTransport):
        assert parameters(impl.exchange) == parameters(ports.Transport.exchange)


def test_remote_results_are_real_views():
    result = bus.RemoteResult(fmax=1e-12, nit=3, message="converged")
    assert isinstance(result, ports.ResultView)
    import numpy as np
    net = bus.RemoteNetwork(np.ones(2), np.zeros(2), np.full(2, 2.0))
    assert isinstance(net, ports.NetworkView)
    with pytest.raises(Exception):
        result.fmax = 1.0  # frozen: what the server reported cannot be edited
